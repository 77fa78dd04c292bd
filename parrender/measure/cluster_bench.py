"""``parrender bench`` on a cluster config: the run on every rank, and rank 0's figures, text, JSON and CSV.

Rank 0 holds them (``cluster.rank.ClusterRun``). Per frame: the wall time on rank 0 (camera sent
to the last rank's compositing done), rank 0's own part, its wait for the other ranks' parts, and
the compositing call; per rank per frame: its part's render time, the bytes it sent and received
compositing (the strategy's rounds plus the gather to rank 0), its messages, its image's
run-length compression ratio and its compositing time. Per frame and in the summary, the
render-time imbalance between the ranks with a part (slowest over mean, ``cluster.balance``); with
the load equalizer between ranks, every frame's shares and the final split. The JSON document is
schema ``parrender-cluster-bench``.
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

from parrender.cluster.balance import balancer_for, imbalance, share_json
from parrender.cluster.launch import ClusterSetup, started
from parrender.measure.run import machine_info, plain
from parrender.measure.summary import stats_ms
from parrender.stopping import report_stopped

SCHEMA = "parrender-cluster-bench"
SCHEMA_VERSION = 1
STAGES = ("wall", "render", "status_wait", "composite")
STAGE_LABELS = {
    "wall": "frame",
    "render": "rank 0 part",
    "status_wait": "wait for ranks",
    "composite": "composite",
}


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
    run: object  # cluster.rank.ClusterRun
    started: str = dataclasses.field(
        default_factory=lambda: _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    )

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
            "summary": self.summary(),
            "frames": [frame_json(f, self.rendering()) for f in self.run.frames],
        }


def _ms(stats: dict) -> str:
    return "-" if stats["median"] is None else f"{stats['median']:.2f} / {stats['p95']:.2f}"


def _kib(value) -> str:
    return "-" if value is None else f"{value / 1024:,.1f}"


def format_report(result: ClusterBenchResult) -> str:
    """eqPly's line, the stages (median / p95 ms) and the per-rank table."""
    s = result.summary()
    fps = s["fps_mean"] or 0.0
    cfg = result.config
    lines = [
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
    how to load the model and make the cameras (rank 0 only), and where to write the results."""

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


def run_cluster_bench(request: BenchRequest) -> int:
    """This rank's side of ``parrender bench`` on a cluster config; rank 0 prints and writes the results."""
    import dataclasses
    import sys

    from parrender.cluster.rank import RankLoop
    from parrender.measure.benchmark import model_info
    from parrender.measure.run import write_outputs

    config = request.config
    with started(config, request.size, request.settings, request.load_model) as setup:
        loop = RankLoop(
            setup.comm,
            setup.renderer,
            setup.strategy,
            setup.options,
            config.cluster.frame_timeout_s,
            config.engine.startup_timeout_s,
            balancer=balancer_for(config, setup),
        )
        if setup.comm.rank != 0:
            return loop.follow()
        camera_at, camera_desc = request.cameras(setup.model)
        run = loop.drive(request.frames, request.warmup, camera_at, progress=request.progress)
        result = ClusterBenchResult(
            config=config_info(config, setup), model=model_info(setup.model, setup.load_s),
            settings=dict(dataclasses.asdict(request.settings)), size=setup.plan.output_size, ranks=setup.comm.size,
            frames_requested=request.frames, warmup=request.warmup, camera=camera_desc, run=run,
        )  # fmt: skip
        print(format_report(result))
        write_outputs(result, request.json, request.csv, write_csv)
        if run.interrupted:
            report_stopped()
            sys.stdout.flush()
            loop.end_interrupted()
        return 0
