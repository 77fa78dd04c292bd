"""The report folder's layout: what it holds, checked before a run and created before its images.

Below ``measure.report`` (which writes the folder's documents) and ``measure.compare`` (which writes
its images as the runs make them), so neither imports the other to make the folder.
"""

from __future__ import annotations

from pathlib import Path

REPORT_FILES = ("index.html", "results.json", "summary.md")
"""The files a report folder holds at its top (``fileio.check_output_dir`` checks them before a run)."""
REPORT_FOLDERS = ("images",)
"""The folders inside a report folder."""


def check_report_dir(out_dir: Path, what: str = "-o") -> None:
    """Refuse, before any run, a report folder whose own entries could not be written (one line)."""
    from parrender import fileio

    fileio.check_output_dir(out_dir, files=REPORT_FILES, folders=REPORT_FOLDERS, what=what)


def make_report_dirs(out_dir: Path) -> Path:
    """Create ``out_dir`` and ``out_dir/images`` (checked first; one-line errors); returns the images folder."""
    from parrender import fileio

    check_report_dir(out_dir)
    fileio.make_output_dir(out_dir)
    return fileio.make_output_dir(out_dir / "images")
