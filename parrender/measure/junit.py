"""Verdicts as JUnit XML (``--junit FILE``), the format CI systems (GitLab, Jenkins, GitHub test
reporters) show as test results: one ``<testsuite>`` per command, one ``<testcase>`` per check.

A check that fails (a regression against a baseline, an image off its golden) carries a
``<failure>`` with the sentence that says why; every case carries its verdict in ``<system-out>``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass


@dataclass(frozen=True)
class Case:
    """One check: its name, the class (command and model) it belongs to, its time, its sentence,
    and the failure message when it failed (None: passed)."""

    name: str
    classname: str
    time_s: float
    output: str
    failure: str | None = None


def junit_xml(suite: str, cases: list[Case]) -> bytes:
    """The JUnit XML document of ``cases`` under one test suite named ``suite``."""
    root = ET.Element("testsuites")
    node = ET.SubElement(
        root,
        "testsuite",
        name=suite,
        tests=str(len(cases)),
        failures=str(sum(1 for c in cases if c.failure is not None)),
        errors="0",
        skipped="0",
        time=f"{sum(c.time_s for c in cases):.3f}",
    )
    for c in cases:
        case = ET.SubElement(node, "testcase", name=c.name, classname=c.classname, time=f"{c.time_s:.3f}")
        if c.failure is not None:
            failure = ET.SubElement(case, "failure", message=c.failure, type="regression")
            failure.text = c.failure
        ET.SubElement(case, "system-out").text = c.output
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True) + b"\n"


def write_junit(path, suite: str, cases: list[Case]) -> None:
    """Write ``cases`` as JUnit XML to ``path`` through the one output writer."""
    from parrender import fileio

    fileio.write_bytes(path, junit_xml(suite, cases))
