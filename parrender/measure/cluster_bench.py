"""``parrender bench`` on a cluster config: the run on every rank, and rank 0's figures, text, JSON and CSV.

Rank 0 holds them (``cluster.rank.ClusterRun``). Per frame: the wall time on rank 0 (camera sent
to the last rank's compositing done), rank 0's own part, its wait for the other ranks' parts, and
the compositing call; per rank per frame: its part's render time, the bytes it sent and received
compositing (the strategy's rounds plus the gather to rank 0), its messages, its image's
run-length compression ratio and its compositing time. Per frame and in the summary, the
render-time imbalance between the ranks with a part (slowest over mean, ``cluster.balance``); with
the load equalizer between ranks, every frame's shares and the final split. The JSON document is
schema ``parrender-cluster-bench``.

``--rounds N`` repeats the run N times, each round with a fresh part on every rank (a local
engine's workers anew) and its own frame loop; all ranks learn each round from rank 0, so they run
the same rounds in the same order. The rounds are judged as on one machine
(``benchmark.assess_rounds``: statistics, noise record, verdict, ``--baseline`` check), with the
noise record of rank 0's machine; rank 0 alone prints and writes, and every rank returns the exit
status it decides (``BenchRequest.finish``).
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import io
import math
import sys
from dataclasses import dataclass

import numpy as np

from parrender.cluster.balance import imbalance, share_json
from parrender.cluster.launch import ClusterSetup
from parrender.measure.run import machine_info, plain
from parrender.measure.summary import stats_ms
from parrender.stopping import report_stopped

SCHEMA = "parrender-cluster-bench"
# 2: repeated rounds (``--rounds``): "rounds_requested", "rounds" (each round's frame times in ms,
#    its start-up per rank), every frame's "round", and as in a bench document "statistics",
#    "noise", "verdict" and, against a baseline file, "baseline"; version 1 files are read as
#    baselines (one round)
SCHEMA_VERSION = 2
STAGES = ("wall", "render", "status_wait", "composite")
STAGE_LABELS = {
    "wall": "frame",
    "render": "rank 0 part",
    "status_wait": "wait for ranks",
    "composite": "composite",
}
VERDICT_STAGES = {
    "render": "rank 0's part",
    "status_wait": "the wait for the other ranks",
    "composite": "compositing",
}
"""The stages a cluster run's verdict may name (the share of the median frame each takes), by their names."""


def _composite_fields(stats) -> dict:
    """A ``CompositeStats`` as plain JSON (the compression ratio None where infinite)."""
    if stats is None:
        return {}
    out = plain(dataclasses.asdict(stats))
    ratio = stats.compression_ratio
    out["compression_ratio"] = ratio if math.isfinite(ratio) else None
    out["image_sizes_exchanged"] = stats.image_sizes_exchanged
    return out


def frame_json(frame, rendering: list[int] | None = None) -> dict:
    """One ``ClusterFrame`` as its JSON record (``rendering``: the ranks with a part, for the imbalance;
    the tasks' shares when the load equalizer moves them)."""
    out = {
        "frame": frame.index,
        "wall_s": frame.wall,
        "render_s": frame.render,
        "status_wait_s": frame.status_wait,
        "composite_s": frame.composite,
        "render_imbalance": frame_imbalance(frame, rendering),
        "ranks": [
            {"rank": r.rank, "render_s": r.render_s, "depth_s": r.depth_s, **_composite_fields(r.composite)}
            for r in frame.ranks
        ],
    }
    if frame.shares is not None:
        out["shares"] = [share_json(s) for s in frame.shares]
    return out


def frame_imbalance(frame, rendering: list[int] | None = None) -> float | None:
    """The frame's render-time imbalance (max / mean) over the ranks ``rendering`` (default: all)."""
    return imbalance([r.render_s for r in frame.ranks if rendering is None or r.rank in rendering])


def per_rank(frames, size: int) -> list[dict]:
    """Per rank: medians (ms, bytes) over the frames of its render, compositing, traffic and compression."""
    out = []
    for rank in range(size):
        rows = [f.ranks[rank] for f in frames if rank < len(f.ranks)]
        comp = [r.composite for r in rows if r.composite is not None]

        def median(values):
            return float(np.median(values)) if len(values) else None

        ratios = [c.compression_ratio for c in comp if math.isfinite(c.compression_ratio)]
        out.append(
            {
                "rank": rank,
                "render_ms": stats_ms([r.render_s for r in rows]),
                "composite_ms": stats_ms([c.seconds for c in comp]),
                "bytes_sent_median": median([c.bytes_sent + c.gather_bytes_sent for c in comp]),
                "bytes_received_median": median([c.bytes_received + c.gather_bytes_received for c in comp]),
                "messages_median": median([c.messages + c.gather_messages for c in comp]),
                "compression_ratio_median": median(ratios),
                "image_sizes_exchanged_median": median([c.image_sizes_exchanged for c in comp]),
            }
        )
    return out


def summary(frames, size: int, rendering: list[int] | None = None) -> dict:
    """Medians and p95 per stage (ms), FPS, the render-time imbalance between the ranks ``rendering``
    (those with a part; default all), the final shares when balanced, and the per-rank table."""
    walls = [f.wall for f in frames]
    total = float(sum(walls))
    ratios = [r for r in (frame_imbalance(f, rendering) for f in frames) if r is not None]
    final = next((f.shares for f in reversed(frames) if f.shares is not None), None)
    return {
        "render_imbalance": {
            "median": float(np.median(ratios)) if ratios else None,
            "p95": float(np.percentile(ratios, 95)) if ratios else None,
            "max": float(max(ratios)) if ratios else None,
        },
        "final_shares": None if final is None else [share_json(s) for s in final],
        "frames": len(frames),
        "wall_total_ms": total * 1000.0,
        "fps_mean": len(frames) / total if total > 0 else None,
        "fps_median": 1.0 / float(np.median(walls)) if walls else None,
        **{f"{stage}_ms": stats_ms([getattr(f, stage) for f in frames]) for stage in STAGES},
        "ranks": per_rank(frames, size),
    }


@dataclasses.dataclass
class ClusterBenchResult:
    """A cluster run's identity and measurements, as rank 0 holds them."""

    config: dict
    model: dict
    settings: dict
    size: tuple[int, int]
    ranks: int
    frames_requested: int
    warmup: int
    camera: str
    run: object  # cluster.rank.ClusterRun: every round's frames (combine_runs)
    started: str = dataclasses.field(
        default_factory=lambda: _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    )
    # repeated rounds (``combine_runs``): what each round measured, and each frame's round
    rounds_requested: int = 1
    rounds: list[dict] = dataclasses.field(default_factory=list)
    frame_rounds: list[int] = dataclasses.field(default_factory=list)
    statistics: dict | None = None  # benchmark.Assessment's
    noise: dict | None = None
    verdict: dict | None = None
    baseline: dict | None = None

    def rounds_ms(self) -> list[list[float]]:
        """Each round's frame times in ms (one round when the run was not repeated)."""
        if self.rounds:
            return [list(r["frames_ms"]) for r in self.rounds]
        return [[1000.0 * f.wall for f in self.run.frames]]

    def stage_medians(self) -> dict:
        """The median ms of the frame and of each ``VERDICT_STAGES`` stage, keyed for the verdict
        (``verdict.bench_verdict``: by the stage's name)."""
        s = self.summary()
        stages = {name: s[f"{key}_ms"]["median"] for key, name in VERDICT_STAGES.items()}
        stages["frame"] = s["wall_ms"]["median"]
        return stages

    def measured_s(self) -> float:
        """The wall time of every measured frame, all rounds together."""
        return float(sum(f.wall for f in self.run.frames))

    def rendering(self) -> list[int]:
        """The ranks with a part to render (the others only composite)."""
        return [i["rank"] for i in self.run.rank_info if i.get("kind") != "empty"] or list(range(self.ranks))

    def summary(self) -> dict:
        """See :func:`summary`."""
        return summary(self.run.frames, self.ranks, self.rendering())

    def to_json(self, command_line: list[str] | None = None) -> dict:
        """The JSON document (schema ``parrender-cluster-bench``)."""
        return {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "complete": self.run.complete,
            "interrupted": self.run.interrupted,
            "started": self.started,
            "command_line": list(command_line if command_line is not None else sys.argv),
            "units": "seconds (keys ending in _ms: milliseconds; bytes as sent on the wire)",
            "machine": machine_info({}),
            "config": self.config,
            "model": self.model,
            "settings": self.settings,
            "size": list(self.size),
            "ranks": self.ranks,
            "rank_info": plain(self.run.rank_info),
            "frames_requested": self.frames_requested,
            "frames_measured": len(self.run.frames),
            "warmup": self.warmup,
            "camera": self.camera,
            "rounds_requested": self.rounds_requested,
            "rounds": self.rounds or [round_json(0, self.run)],
            "statistics": self.statistics,
            "noise": self.noise,
            "verdict": self.verdict,
            "baseline": self.baseline,
            "summary": self.summary(),
            "frames": self.frames_json(),
        }

    def frames_json(self) -> list[dict]:
        """Every measured frame as its JSON record (with its ``round`` when the run was repeated)."""
        records = [frame_json(f, self.rendering()) for f in self.run.frames]
        for record, r in zip(records, self.frame_rounds):
            record["round"] = r
        return records


def round_json(index: int, run) -> dict:
    """One round (a ``ClusterRun``) as the JSON ``rounds`` record: whether it completed, each rank's
    part start-up, and its frames' wall times in ms (what the statistics and a baseline read)."""
    return {
        "round": index,
        "complete": run.complete,
        "startup_s": max((float(i.get("startup_s") or 0.0) for i in run.rank_info), default=0.0),
        "rank_startup_s": [i.get("startup_s") for i in run.rank_info],
        "frames_ms": [1000.0 * f.wall for f in run.frames],
    }


@dataclass(frozen=True)
class CombinedRounds:
    """The rounds of a cluster run as one: ``run`` (a ``ClusterRun`` of every round's frames), the
    rounds' JSON records (``round_json``) and each frame's round."""

    run: object  # cluster.rank.ClusterRun
    rounds: list[dict]
    frame_rounds: list[int]


def combine_runs(runs: list, requested: int) -> CombinedRounds:
    """``runs`` (one ``ClusterRun`` per round, in order) as one: every round's frames, the first
    round's rank table, complete when all ``requested`` rounds completed."""
    from parrender.cluster.rank import ClusterRun

    combined = ClusterRun(
        frames=[f for r in runs for f in r.frames],
        rank_info=list(runs[0].rank_info) if runs else [],
        complete=len(runs) == requested and all(r.complete for r in runs),
        interrupted=any(r.interrupted for r in runs),
    )
    return CombinedRounds(
        combined,
        [round_json(i, r) for i, r in enumerate(runs)],
        [i for i, r in enumerate(runs) for _ in r.frames],
    )


def _ms(stats: dict) -> str:
    return "-" if stats["median"] is None else f"{stats['median']:.2f} / {stats['p95']:.2f}"


def _kib(value) -> str:
    return "-" if value is None else f"{value / 1024:,.1f}"


def format_report(result: ClusterBenchResult) -> str:
    """eqPly's line, the stages (median / p95 ms) and the per-rank table."""
    s = result.summary()
    fps = s["fps_mean"] or 0.0
    cfg = result.config
    lines = [f"verdict: {result.verdict['text']}", ""] if result.verdict else []
    lines += [
        f"{s['wall_total_ms']:.1f} ms for {s['frames']} frames @ {fps:.2f} FPS",
        (
            f"config {cfg['name']} over {result.ranks} ranks ({cfg['mode']}), compositing {cfg['compositing']}"
            f"{' k=' + str(cfg['options']['k']) if 'k' in cfg['options'] else ''}"
            f"{' interlaced' if cfg['options'].get('interlace') else ''}, depth {cfg['depth_transfer']}, "
            f"{result.size[0]}x{result.size[1]}"
        ),
        "",
        f"{'stage':<16} {'median / p95 ms':>18}",
    ]
    for stage in STAGES:
        lines.append(f"{STAGE_LABELS[stage]:<16} {_ms(s[stage + '_ms']):>18}")
    lines += ["", _balance_line(cfg, s)]
    lines += [
        "",
        (
            f"{'rank':>4} {'part':<7} {'tasks':<10} {'render ms':>16} {'composite ms':>16} {'sent KiB':>10} "
            f"{'recv KiB':>10} {'msgs':>5} {'RLE x':>6}"
        ),
    ]
    info = {i.get("rank"): i for i in result.run.rank_info}
    for row in s["ranks"]:
        part = info.get(row["rank"], {})
        ratio = row["compression_ratio_median"]
        lines.append(
            f"{row['rank']:>4} {part.get('kind', '?'):<7} {','.join(map(str, part.get('tasks', []))) or '-':<10} "
            f"{_ms(row['render_ms']):>16} {_ms(row['composite_ms']):>16} {_kib(row['bytes_sent_median']):>10} "
            f"{_kib(row['bytes_received_median']):>10} "
            f"{'-' if row['messages_median'] is None else int(row['messages_median']):>5} "
            f"{'-' if ratio is None else f'{ratio:.1f}':>6}"
        )
    lines.append(
        "(per rank: medians over the frames; bytes and messages of compositing and the gather to rank 0)"
    )
    from parrender.measure.bench_text import judged_lines

    lines += judged_lines(
        result.statistics, len(result.rounds or [0]), "part on every rank", result.noise, result.baseline
    )
    return "\n".join(lines)


def _balance_line(cfg: dict, s: dict) -> str:
    """The render-time imbalance between ranks and, when balanced, the final split."""
    spread = s["render_imbalance"]
    text = "render imbalance between ranks (max / mean): " + (
        "-" if spread["median"] is None else f"median {spread['median']:.2f}, p95 {spread['p95']:.2f}"
    )
    text += f"; balance {cfg.get('balance', 'none')}"
    final = s["final_shares"]
    if final is not None:
        if cfg["mode"] == "db":
            split = " | ".join(f"[{f['db_range'][0]:.3f}, {f['db_range'][1]:.3f})" for f in final)
        else:
            split = " | ".join("{}x{}+{}+{}".format(*f["viewport"][2:], *f["viewport"][:2]) for f in final)
        text += f", final split {split}"
    return text


def write_csv(path, result: ClusterBenchResult) -> None:
    """One row per frame per rank."""
    fields = [
        "frame",
        "rank",
        "wall_ms",
        "render_ms",
        "composite_ms",
        "bytes_sent",
        "bytes_received",
        "messages",
        "compression_ratio",
    ]
    from parrender import fileio

    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(fields)
    for frame in result.run.frames:
        for r in frame.ranks:
            c = r.composite
            ratio = c.compression_ratio if c is not None else None
            writer.writerow(
                [
                    frame.index,
                    r.rank,
                    f"{frame.wall * 1000:.3f}",
                    f"{r.render_s * 1000:.3f}",
                    "" if c is None else f"{c.seconds * 1000:.3f}",
                    "" if c is None else c.bytes_sent + c.gather_bytes_sent,
                    "" if c is None else c.bytes_received + c.gather_bytes_received,
                    "" if c is None else c.messages + c.gather_messages,
                    "" if ratio is None or not math.isfinite(ratio) else f"{ratio:.3f}",
                ]
            )
    fileio.write_text(path, text.getvalue())


@dataclass
class BenchRequest:
    """What ``parrender bench`` hands a cluster run: the config, frame size and settings, the frames,
    how to load the model and make the cameras (rank 0 only), where to write the results, the
    rounds, the baseline file to compare with (rank 0 reads it) and its threshold, and ``finish``:
    rank 0's last step after the report and the files (the busy warning, ``--junit``), which returns
    the run's exit status (every rank returns it)."""

    config: object
    size: tuple[int, int]
    settings: object
    frames: int
    warmup: int
    load_model: object  # () -> (model, load seconds)
    cameras: object  # model -> (camera_at, description); called on rank 0
    json: object = None
    csv: object = None
    progress: object = None
    rounds: int = 1
    baseline: object = None  # a path: an earlier bench JSON (on one machine or across ranks)
    max_slowdown: float = 0.05
    finish: object = None  # (ClusterBenchResult) -> exit status; None: 0


def config_info(config, setup: ClusterSetup) -> dict:
    """The JSON description of the cluster config as run."""
    return {
        "name": config.name,
        "source": config.source,
        "mode": setup.plan.mode,
        "ranks": setup.comm.size,
        "compositing": setup.strategy_name,
        "options": dict(setup.options),
        "depth_transfer": config.engine.depth_transfer,
        "frame_timeout_s": config.cluster.frame_timeout_s,
        "balance": "load" if config.balances() else "none",
        "tasks": [
            {
                "index": t.index,
                "node": setup.ranks[t.index],
                "eye": t.share.eye,
                "viewport": list(t.share.viewport),
                "db_range": list(t.share.db_range),
            }
            for t in setup.plan.tasks
        ],
    }


def identity_of(config, setup, settings) -> dict:
    """What a baseline check compares of this run (``baseline.identity``), before any frame: the
    ranks, model, config as run, output size and settings, as the JSON document records them."""
    from parrender.measure.benchmark import model_info

    return plain(
        {
            "ranks": setup.comm.size,
            "model": model_info(setup.model, setup.load_s),
            "config": config_info(config, setup),
            "size": list(setup.plan.output_size),
            "settings": dataclasses.asdict(settings),
        }
    )


def _vet_on_rank0(request: BenchRequest, setup) -> tuple[dict | None, float]:
    """Rank 0, before any rank renders: the baseline document (None: none given), refused in one
    line when it is not of this run, and the planted-slowdown test aid's share."""
    from parrender.measure.baseline import load_baseline, mismatch
    from parrender.measure.benchmark import planted_slowdown

    slowdown = planted_slowdown()
    if request.baseline is None:
        return None, slowdown
    base_doc = load_baseline(request.baseline)
    why = mismatch(identity_of(request.config, setup, request.settings), base_doc)
    if why is not None:
        raise ValueError(f"{request.baseline}: not a baseline of this run: {why}")
    return base_doc, slowdown


ROUND = "round"
EXIT = "exit"
REFUSED = "refused"
"""Rank 0's word to every rank before each round (``{ROUND: i}``), once the rounds are over
(``{EXIT: status}``), or when the run was refused before any frame (``{REFUSED: True}``)."""


def run_cluster_bench(request: BenchRequest) -> int:
    """This rank's side of ``parrender bench`` on a cluster config; rank 0 prints and writes the
    results, and every rank returns rank 0's exit status (see the module docstring)."""
    from parrender.cluster.launch import open_cluster

    config = request.config
    setup = open_cluster(config, request.size, request.settings, request.load_model)
    if setup.comm.rank != 0:
        return _follow_rounds(config, setup)
    try:
        base_doc, slowdown = _vet_on_rank0(request, setup)
    except BaseException:
        setup.comm.bcast_object({REFUSED: True})
        raise
    code = 2  # what the other ranks return should rank 0 fail on its way
    try:
        code = _drive_rounds(request, setup, base_doc, slowdown)
    finally:
        setup.comm.bcast_object({EXIT: code})
    return code


def _loop(config, setup):
    from parrender.cluster.rank import RankLoop

    return RankLoop.for_setup(config, setup)


def _follow_rounds(config, setup) -> int:
    """Every rank but 0: run each round rank 0 announces (a fresh part and frame loop), then return
    rank 0's exit status."""
    from parrender.cluster.launch import part_started

    while True:
        word = setup.comm.bcast_object(None)
        if REFUSED in word:
            raise ValueError("rank 0 refused the run")  # rank 0 printed why; this rank stays quiet
        if EXIT in word:
            return int(word[EXIT])
        with part_started(setup, config):
            _loop(config, setup).follow()


def _drive_rounds(request: BenchRequest, setup, base_doc, slowdown: float) -> int:
    """Rank 0: the rounds, each with a fresh part on every rank; then the judgement, the report,
    the files and ``request.finish``'s exit status. After Ctrl-C (or SIGTERM) it writes what was
    measured and ends every rank (130 or 143), as a single round does."""
    from parrender.cluster.launch import start_part
    from parrender.measure.benchmark import assess_rounds
    from parrender.measure.noise import machine_state
    from parrender.measure.run import write_outputs

    config = request.config
    camera_at, camera_desc = request.cameras(setup.model)
    runs = []
    before = machine_state()
    loop = None
    for r in range(request.rounds):
        setup.comm.bcast_object({ROUND: r})
        renderer = start_part(setup, config)
        try:
            loop = _loop(config, setup)
            run = loop.drive(
                request.frames, request.warmup, camera_at, progress=request.progress,
                label=f"round {r + 1}/{request.rounds}" if request.rounds > 1 else "",
                announce=r == 0, slowdown=slowdown,
            )  # fmt: skip
        except BaseException:
            renderer.close()
            raise
        runs.append(run)
        if run.interrupted:
            # no further round; the part stays up until the results are out (end_interrupted stops it)
            break
        renderer.close()
    combined = combine_runs(runs, request.rounds)
    result = ClusterBenchResult(
        config=config_info(config, setup), model=_model_info(setup),
        settings=dict(dataclasses.asdict(request.settings)), size=setup.plan.output_size, ranks=setup.comm.size,
        frames_requested=request.frames, warmup=request.warmup, camera=camera_desc, run=combined.run,
        rounds_requested=request.rounds, rounds=combined.rounds, frame_rounds=combined.frame_rounds,
    )  # fmt: skip
    if result.run.frames:
        judged = assess_rounds(
            config.name, result.rounds_ms(), result.stage_medians(), before, machine_state(), base_doc,
            str(request.baseline), request.max_slowdown, stages=tuple(VERDICT_STAGES.values()),
        )  # fmt: skip
        result.statistics, result.noise = judged.statistics, judged.noise
        result.verdict, result.baseline = judged.verdict, judged.baseline
    print(format_report(result))
    write_outputs(result, request.json, request.csv, write_csv)
    code = request.finish(result) if request.finish is not None else 0
    if result.run.interrupted:
        report_stopped()
        sys.stdout.flush()
        loop.end_interrupted()
    return code


def _model_info(setup) -> dict:
    from parrender.measure.benchmark import model_info

    return model_info(setup.model, setup.load_s)
