"""``parrender tune``'s study: every shipped config crossed with the balance modes, measured in
interleaved rounds within a time budget, and the fastest recommended by its ratio to ``single``.

A short probe run of ``single`` gives the cost model (startup plus frames) that sizes the frames
per run; rounds then run every planned candidate once each, in alternating order (A B C, C B A,
...), so that drift on a noisy machine hits every candidate alike. A candidate's figure is the
median over rounds of its FPS divided by ``single``'s FPS in the same round.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import statistics
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from parrender.measure.run import Progress
from parrender.measure.statistics import rotation

if TYPE_CHECKING:  # the config module loads only when a study runs
    from parrender.config import Config

SCHEMA = "parrender-tune"
# 2: "verdict"; the recommendation is the fastest only when faster beyond noise, else the simplest
#    candidate within noise of it; rounds rotate (A B C, B C A, ...)
SCHEMA_VERSION = 2
BASELINE = "single"
"""The shipped config every candidate's FPS is divided by."""
DEFAULT_BUDGET_S = 120.0
ROUNDS = 3
"""Rounds the plan aims for; fewer (down to one) when the budget cannot hold three, and more
rounds run (up to this) when the measured runs leave room for them."""
WARMUP = 5
"""Frames before measuring: JIT and caches, and time for the load equalizer to settle."""
PROBE_WARMUP = 2
PROBE_FRAMES = 5
"""The probe: enough frames for a median frame time, few enough to leave the budget to the study."""
MIN_FRAMES = 10
MAX_FRAMES = 120
"""Measured frames per run: at least enough for a median, at most one loop of the shipped paths."""
FRAME_COST_MARGIN = 1.5
"""A candidate's frame is estimated as the probe's median frame times this. Measured on 2 cores,
1280x720, default model: parallel frames were 0.9-2x single's (eye-2 3x), and the probe's own
frames, right after start, ran 1.3x slower than single's later runs. Only round one relies on it:
later runs are checked against their own last run."""


@dataclass(frozen=True)
class Candidate:
    """One shipped config run with one balance mode."""

    name: str  # the shipped config's file stem
    balance: str  # config.BALANCE_MODES
    path: Path  # the shipped TOML (the written config starts from its text)
    config: Config  # balance mode applied

    @property
    def label(self) -> str:
        """``2d-2`` for the static split, ``2d-2+load`` balanced."""
        return self.name if self.balance == "none" else f"{self.name}+{self.balance}"

    @property
    def workers(self) -> int:
        """Worker processes the candidate starts."""
        return self.config.worker_count()


@dataclass(frozen=True)
class Unbalanceable:
    """A shipped config a balance mode does not apply to, and why (its ``ConfigError``)."""

    name: str
    balance: str
    reason: str


def shipped_candidates(config_dir: Path) -> tuple[list[Candidate], list[Unbalanceable]]:
    """Every shipped config with ``balance = none`` and, where it has a 2d/db compound to balance,
    ``load``; ``single`` first. Configs a mode cannot balance come back with the reason. Cluster
    configs (``[cluster]`` / ``node`` keys) are left out: they run across MPI ranks, and on one
    machine they are the same decomposition as the plain config they mirror."""
    from parrender.config import BALANCE_MODES, ConfigError, load_config

    paths = sorted(config_dir.glob("*.toml"), key=lambda p: (p.stem != BASELINE, p.stem))
    if not paths or paths[0].stem != BASELINE:
        raise ValueError(
            f"{config_dir}: no {BASELINE}.toml among the shipped configs: nothing to compare with"
        )
    candidates, refused = [], []
    for path in paths:
        base = load_config(path)
        if base.cluster is not None:
            continue
        for mode in BALANCE_MODES:
            if mode == base.balance.mode:
                config = base
            else:
                try:
                    config = base.with_balance_mode(mode)
                except ConfigError as exc:
                    refused.append(Unbalanceable(path.stem, mode, str(exc)))
                    continue
            candidates.append(Candidate(path.stem, mode, path, config))
    return candidates, refused


@dataclass(frozen=True)
class Probe:
    """The short ``single`` run the plan is sized from."""

    wall_s: float  # the whole run: startup, frames, shutdown
    startup_s: float
    frame_s: float  # median frame

    def run_estimate_s(self, candidate: Candidate, frames: int, warmup: int) -> float:
        """Estimated wall time of one run of ``candidate`` (startup, warm-up and measured frames).

        Startup and shutdown scale with the workers: each is a process of its own that loads the
        model on the same cores (measured on 2 cores: 2 workers 1.9-2.1x, 4 workers 3.5-4.2x the
        probe's fixed cost).
        """
        fixed = self.wall_s - (PROBE_WARMUP + PROBE_FRAMES) * self.frame_s
        startup = max(fixed, self.startup_s) * candidate.workers
        return startup + (warmup + frames) * self.frame_s * FRAME_COST_MARGIN


@dataclass(frozen=True)
class TunePlan:
    """Frames per run, rounds, the candidates that fit the budget and those left out."""

    frames: int
    warmup: int
    rounds: int
    candidates: tuple[Candidate, ...]
    left_out: tuple[Candidate, ...]
    estimate_s: float  # the planned rounds' estimated wall time


def plan_runs(
    candidates: list[Candidate], probe: Probe, budget_s: float, rounds_wanted: int = ROUNDS
) -> TunePlan:
    """The plan that fits ``budget_s`` (the time left after the probe).

    Measuring every candidate comes first, then rounds (down to one), then frames (between
    ``MIN_FRAMES`` and ``MAX_FRAMES``); when even one round of minimum runs does not fit, the last
    candidates are left out. A ``ValueError`` when not even ``single`` and one candidate fit.
    """

    def cost(chosen, frames):
        return sum(probe.run_estimate_s(c, frames, WARMUP) for c in chosen)

    for count in range(len(candidates), 1, -1):
        chosen = candidates[:count]
        for rounds in range(rounds_wanted, 0, -1):
            if rounds * cost(chosen, MIN_FRAMES) > budget_s:
                continue
            # cost is linear in frames: solve for the most frames the budget holds
            per_frame = cost(chosen, MIN_FRAMES + 1) - cost(chosen, MIN_FRAMES)
            spare = budget_s / rounds - cost(chosen, MIN_FRAMES)
            frames = MAX_FRAMES if per_frame <= 0 else min(MAX_FRAMES, MIN_FRAMES + int(spare // per_frame))
            return TunePlan(
                frames,
                WARMUP,
                rounds,
                tuple(chosen),
                tuple(candidates[count:]),
                rounds * cost(chosen, frames),
            )
    need = cost(candidates[:2], MIN_FRAMES)
    raise ValueError(
        f"--budget {budget_s:.3g} s (after a {probe.wall_s:.2f} s probe) is too small: one run of "
        f"{candidates[0].label} and {candidates[1].label} needs about {need:.2f} s"
    )


@dataclass(frozen=True)
class RunFigures:
    """What one run of one candidate in one round measured."""

    round: int
    label: str
    frames: int
    wall_s: float
    fps_median: float | None  # 1000 / median frame ms (several frames in flight: the throughput)
    frame_ms_median: float | None
    imbalance_median: float | None
    idle_share_median: float | None
    complete: bool

    @classmethod
    def of(cls, round_index: int, label: str, wall_s: float, result) -> RunFigures:
        """The figures of a ``BenchResult``."""
        summary = result.summary()
        frame_ms = summary["frame_ms"]["median"] if summary["frames"] else None
        # with several frames in flight (dplex) a frame's time is its latency, not the rate frames come at
        fps = (
            summary["throughput_fps"] if getattr(result, "frames_in_flight", 1) > 1 else summary["fps_median"]
        )
        return cls(
            round_index,
            label,
            summary["frames"],
            wall_s,
            fps,
            frame_ms,
            summary["imbalance_median"],
            summary["idle_share_median"],
            result.complete,
        )


@dataclass(frozen=True)
class CandidateFigures:
    """One candidate over the rounds: its runs, per-round ratios to ``single`` and their median."""

    label: str
    runs: tuple[RunFigures, ...]
    ratios: tuple[float, ...]  # one per round in which both it and single completed
    ratio_median: float | None
    fps_median: float | None  # median over its completed rounds

    def to_json(self) -> dict:
        """The JSON record of the candidate's measurements."""
        return {
            "label": self.label,
            "ratio_median": self.ratio_median,
            "ratios": list(self.ratios),
            "fps_median": self.fps_median,
            "rounds": [dataclasses.asdict(r) for r in self.runs],
        }


@dataclass
class TuneResult:
    """The whole study: plan, every run, what was skipped and why, and the recommendation."""

    plan: TunePlan
    probe: Probe
    budget_s: float
    refused: list[Unbalanceable]
    runs: list[RunFigures] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)  # label -> why it was not (fully) measured
    interrupted: bool = False
    elapsed_s: float = 0.0
    started: str = ""
    noise: dict | None = None  # ``noise.NoiseRecord.to_json`` of the study

    @property
    def complete(self) -> bool:
        """Every planned run was measured."""
        return not self.interrupted and len([r for r in self.runs if r.complete]) >= self.plan.rounds * len(
            self.plan.candidates
        )

    @property
    def rounds_run(self) -> int:
        """Rounds in which anything ran: the plan's, fewer when the budget ran out, more when they fit."""
        return len({r.round for r in self.runs})

    def figures(self) -> list[CandidateFigures]:
        """Per candidate of the plan (in plan order): runs, ratios to single and medians."""
        base = {
            r.round: r.fps_median for r in self.runs if r.label == BASELINE and r.complete and r.fps_median
        }
        out = []
        for cand in self.plan.candidates:
            runs = tuple(r for r in self.runs if r.label == cand.label)
            good = [r for r in runs if r.complete and r.fps_median]
            ratios = tuple(r.fps_median / base[r.round] for r in good if r.round in base)
            out.append(
                CandidateFigures(
                    cand.label,
                    runs,
                    ratios,
                    statistics.median(ratios) if ratios else None,
                    statistics.median(r.fps_median for r in good) if good else None,
                )
            )
        return out

    def contenders(self) -> list:
        """The candidates as the verdict reads them (``verdict.Contender``): per round the figure of
        each run (1000 / its FPS), the speedup from per-round ratios, simplicity = (workers,
        balanced, plan order)."""
        from parrender.measure.statistics import setting_figures
        from parrender.measure.verdict import Contender

        rounds = max((r.round for r in self.runs), default=-1) + 1

        def per_round(label):
            out = [None] * rounds
            for r in self.runs:
                if r.label == label and r.complete and r.fps_median:
                    out[r.round] = [1000.0 / r.fps_median]
            return out

        base = per_round(BASELINE)
        out = []
        for order, cand in enumerate(self.plan.candidates):
            mine = per_round(cand.label)
            if not any(mine):
                continue
            figures = setting_figures(cand.label, mine, None if cand.label == BASELINE else base)
            simplicity = (cand.workers, cand.balance != "none", order)
            out.append(Contender(cand.label, cand.workers, figures, tuple(mine), {}, (), simplicity))
        return out

    def verdict(self):
        """``(recommended Candidate or None, verdict.Verdict)``: the fastest only when it is faster
        beyond noise than every simpler candidate, else the simplest within noise of it
        (``verdict.simplest_within_noise``)."""
        from parrender.measure.verdict import simplest_within_noise

        pick, verdict = simplest_within_noise(self.contenders(), BASELINE)
        if pick is None:
            return None, verdict
        return next(c for c in self.plan.candidates if c.label == pick.name), verdict

    def best(self) -> Candidate | None:
        """The recommended candidate (``verdict``; None when nothing was compared)."""
        return self.verdict()[0]

    def to_json(self, command_line: list[str], model: dict, size: tuple[int, int], camera: str) -> dict:
        """The JSON document: plan, probe, every candidate's rounds, skips and the recommendation."""
        best = self.best()
        return {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "complete": self.complete,
            "interrupted": self.interrupted,
            "started": self.started,
            "command_line": list(command_line),
            "units": "seconds (keys ending in _ms: milliseconds)",
            "model": model,
            "size": list(size),
            "camera": camera,
            "budget_s": self.budget_s,
            "elapsed_s": self.elapsed_s,
            "baseline": BASELINE,
            "probe": dataclasses.asdict(self.probe),
            "plan": {
                "frames": self.plan.frames,
                "warmup": self.plan.warmup,
                "rounds": self.plan.rounds,
                "estimate_s": self.plan.estimate_s,
                "rounds_run": self.rounds_run,
                "candidates": [c.label for c in self.plan.candidates],
                "left_out": [c.label for c in self.plan.left_out],
            },
            "not_balanceable": [dataclasses.asdict(u) for u in self.refused],
            "skipped": dict(self.skipped),
            "candidates": [f.to_json() for f in self.figures()],
            "recommended": best.label if best is not None else None,
            "verdict": self.verdict()[1].to_json(),
            "noise": self.noise,
        }


def run_tune(
    model,
    size,
    settings,
    camera_at: Callable,
    camera_desc: str,
    budget_s: float,
    config_dir: Path,
    progress: Progress | None = None,
    load_s: float = 0.0,
    rounds: int = ROUNDS,
) -> TuneResult:
    """Probe, plan and run the interleaved rounds within ``budget_s`` (from the probe's start).

    A run is not started when the time so far plus its estimate (its own last run once it has one)
    would pass the budget; it and the rest are recorded in ``skipped``. Ctrl-C ends the study with
    the runs measured so far (``interrupted``). A ``ValueError`` when the budget holds nothing.
    """
    from parrender.measure.benchmark import run_benchmark
    from parrender.measure.noise import judge, machine_state
    from parrender.parallel.engine import WorkerError

    progress = progress or Progress(enabled=False)
    before = machine_state()
    candidates, refused = shipped_candidates(config_dir)
    if len(candidates) < 2:
        raise ValueError(f"{config_dir}: only {BASELINE} is shipped: nothing to compare it with")
    started = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    t_start = time.perf_counter()
    probe_result = run_benchmark(
        model,
        candidates[0].config,
        size,
        settings,
        PROBE_FRAMES,
        PROBE_WARMUP,
        camera_at,
        camera_desc,
        progress=progress,
        load_s=load_s,
        label="probe",
    )
    probe_wall = time.perf_counter() - t_start
    if probe_result.interrupted:
        raise KeyboardInterrupt
    summary = probe_result.summary()
    probe = Probe(probe_wall, probe_result.startup_s, summary["frame_ms"]["median"] / 1000.0)
    plan = plan_runs(candidates, probe, budget_s - probe_wall, rounds)
    result = TuneResult(plan, probe, budget_s, refused, started=started)
    for cand in plan.left_out:
        result.skipped[cand.label] = "left out by the plan: the budget does not hold it"
    last_wall: dict[str, float] = {}
    failed: set[str] = set()
    stop = False
    try:
        for rnd in range(rounds):
            # a round beyond the plan runs only if the runs as measured show it fits whole
            if rnd >= plan.rounds and (
                stop or time.perf_counter() - t_start + sum(last_wall.values()) > budget_s
            ):
                break
            order = rotation(plan.candidates, rnd)
            for cand in order:
                if cand.label in failed:
                    continue
                elapsed = time.perf_counter() - t_start
                estimate = last_wall.get(cand.label, probe.run_estimate_s(cand, plan.frames, plan.warmup))
                if stop or elapsed + estimate > budget_s:
                    stop = True
                    why = f"round {rnd + 1} onward not run: the budget would be exceeded"
                    result.skipped.setdefault(cand.label, why)
                    continue
                t0 = time.perf_counter()
                try:
                    run = run_benchmark(
                        model,
                        cand.config,
                        size,
                        settings,
                        plan.frames,
                        plan.warmup,
                        camera_at,
                        camera_desc,
                        progress=progress,
                        label=f"round {rnd + 1} {cand.label}",
                    )
                except WorkerError as exc:
                    # one failing config does not end the study: it drops out, the others go on
                    failed.add(cand.label)
                    result.skipped[cand.label] = f"failed in round {rnd + 1}: {exc}"
                    continue
                last_wall[cand.label] = time.perf_counter() - t0
                result.runs.append(RunFigures.of(rnd, cand.label, last_wall[cand.label], run))
                if run.interrupted:
                    result.interrupted = True
                    break
            if result.interrupted:
                break
    except KeyboardInterrupt:
        # Ctrl-C between a run's frames (building an engine, timing a run): the runs so far stand
        result.interrupted = True
    result.elapsed_s = time.perf_counter() - t_start
    spreads = {c.name: c.figures.spread for c in result.contenders()}
    over = next((c.figures.spread_over for c in result.contenders()), "rounds")
    result.noise = judge(before, machine_state(), spreads, over).to_json()
    return result


def text_table(result: TuneResult) -> str:
    """The study as a text table, fastest first, then what was skipped or could not be balanced."""
    figures = sorted(result.figures(), key=lambda f: -(f.ratio_median or -math.inf))
    rows = [("candidate", "FPS", "x single", "per round", "imbalance", "rounds")]
    for f in figures:
        good = [r for r in f.runs if r.complete]
        imb = [r.imbalance_median for r in good if r.imbalance_median is not None]
        rows.append(
            (
                f.label,
                f"{f.fps_median:.2f}" if f.fps_median else "-",
                f"{f.ratio_median:.2f}x" if f.ratio_median is not None else "-",
                ", ".join(f"{r:.2f}" for r in f.ratios) or "-",
                f"{statistics.median(imb):.2f}" if imb else "-",
                str(len(good)),
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = [
        "  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths)))
        for row in rows
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    for label, why in result.skipped.items():
        lines.append(f"skipped {label}: {why}")
    for u in result.refused:
        lines.append(f"not measured {u.name}+{u.balance}: no 2d or db compound to balance")
    return "\n".join(lines)


def tuned_config_text(candidate: Candidate, comment: list[str]) -> str:
    """The shipped config's TOML with ``comment`` lines on top and, when ``candidate`` is balanced,
    ``[balance] mode`` set; checked to load back as the candidate's config."""
    from parrender.config import parse_config

    text = candidate.path.read_text()
    data = tomllib.loads(text)
    if candidate.balance != data.get("balance", {}).get("mode", "none"):
        if "balance" not in data:
            text = text.rstrip("\n") + f'\n\n[balance]\nmode = "{candidate.balance}"\n'
        else:
            text = _set_balance_mode(text, candidate.balance, candidate.path)
    out = "".join(f"# {line}\n" for line in comment) + text
    loaded = parse_config(tomllib.loads(out), str(candidate.path))
    if loaded.balance.mode != candidate.balance or loaded.worker_count() != candidate.workers:
        raise ValueError(f"{candidate.path}: could not set balance.mode = {candidate.balance!r} in its text")
    return out


def _set_balance_mode(text: str, mode: str, path: Path) -> str:
    """``text`` with the ``[balance]`` table's ``mode`` line replaced (or added under its header)."""
    lines = text.splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "[balance]")
    except StopIteration:
        raise ValueError(
            f"{path}: its balance table is not a [balance] header: cannot set the mode"
        ) from None
    end = next((i for i in range(start + 1, len(lines)) if lines[i].lstrip().startswith("[")), len(lines))
    body = [line for line in lines[start + 1 : end] if line.split("=")[0].strip() != "mode"]
    return "\n".join(lines[: start + 1] + [f'mode = "{mode}"'] + body + lines[end:]) + "\n"
