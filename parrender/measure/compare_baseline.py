"""``compare --baseline DIR``: every config of a comparison checked against its run in an earlier
report folder (``DIR/results.json``), with the rule of ``baseline`` (slower beyond both the
threshold and the noise is a regression); and a comparison's verdicts as JUnit test cases.
"""

from __future__ import annotations

import json
from pathlib import Path

from parrender.measure import baseline as baselines
from parrender.measure.junit import Case

COMPARE_SCHEMA = "parrender-compare"


def load_compare_baseline(folder) -> dict:
    """``folder/results.json`` (or the file itself); ``ValueError`` in one line when it is not a comparison."""
    folder = Path(folder)
    path = folder / "results.json" if folder.is_dir() else folder
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"{path}: baseline report not found (give a compare -o folder)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable compare results.json ({exc})") from None
    if (
        not isinstance(doc, dict)
        or doc.get("schema") != COMPARE_SCHEMA
        or not isinstance(doc.get("models"), list)
    ):
        raise ValueError(f"{path}: not a parrender compare results.json (schema {COMPARE_SCHEMA!r} expected)")
    return doc


def _base_run(base_doc: dict, model_hash: str, config: str) -> tuple[dict, dict] | None:
    for entry in base_doc["models"]:
        if entry["model"].get("content_hash") != model_hash:
            continue
        for run in entry["runs"]:
            if run["config"]["name"] == config and run.get("frames"):
                return entry, run
    return None


def refuse_other_models(where, base_doc: dict, models: list, configs: list, size) -> None:
    """Refuse, before any run, a baseline without a run of every (model, config) or of another size."""
    if list(base_doc.get("size") or []) != list(size):
        got = "x".join(map(str, base_doc.get("size") or ["?"]))
        raise ValueError(
            f"{where}: not a baseline of this run: size differs: {size[0]}x{size[1]} here, {got} there"
        )
    for model in models:
        for config in configs:
            if _base_run(base_doc, model.content_hash, config.name) is None:
                raise ValueError(
                    f"{where}: not a baseline of this run: no measured run of config {config.name!r} on "
                    f"model {model.name!r} (content hash {model.content_hash[:16]})"
                )


def _identity(doc: dict, entry: dict, run: dict) -> dict:
    return {
        "model": entry["model"],
        "config": run["config"],
        "size": doc.get("size"),
        "settings": run["settings"],
    }


def check_compare(doc: dict, base_doc: dict, name: str, max_slowdown: float) -> None:
    """Each run of ``doc`` gains ``baseline``: its ``BaselineCheck`` against the same model and
    config in ``base_doc`` (or ``{"mismatch": ...}`` when the settings differ, which fails too)."""
    from parrender.measure.compare import rounds_ms_of

    for entry in doc["models"]:
        for run in entry["runs"]:
            found = _base_run(base_doc, entry["model"].get("content_hash"), run["config"]["name"])
            if found is None or not run.get("frames"):
                continue
            base_entry, base_run = found
            why = baselines.mismatch(_identity(doc, entry, run), _identity(base_doc, base_entry, base_run))
            if why is not None:
                text = f"against {name}: not comparable: {why}"
                run["baseline"] = {"baseline": name, "regressed": True, "mismatch": why, "text": text}
                continue
            here = [r for r in rounds_ms_of(run, len(run.get("rounds") or [0])) if r]
            there = [r for r in rounds_ms_of(base_run, len(base_run.get("rounds") or [0])) if r]
            run["baseline"] = baselines.check(here, there, max_slowdown, name).to_json()


def compare_junit_cases(doc: dict) -> list[Case]:
    """One JUnit case per (model, config): its verdict sentence; failed on a regression against the
    baseline, and, for a study ended by a worker failure, one failed case saying so."""
    cases = []
    for entry in doc["models"]:
        model = entry["model"]["name"]
        verdict = (entry.get("verdict") or {}).get("text", "")
        losses = (entry.get("verdict") or {}).get("losses", {})
        for run in entry["runs"]:
            config = run["config"]["name"]
            base = run.get("baseline")
            st = run.get("statistics") or {}
            speed = (st.get("speedup") or {}).get("value")
            out = f"{config}: " + (f"{speed:.2f}x single. " if speed else "") + losses.get(config, "")
            cases.append(Case(
                name=config, classname=f"parrender.compare.{model}",
                time_s=sum(f["wall"] for f in run.get("frames") or []),
                output=(out.strip() + "\n" + verdict).strip() + ("\n" + base["text"] if base else ""),
                failure=base["text"] if base and base.get("regressed") else None,
            ))  # fmt: skip
    if doc.get("failure"):
        cases.append(Case("study", "parrender.compare", 0.0, doc["failure"], f"incomplete: {doc['failure']}"))
    return cases
