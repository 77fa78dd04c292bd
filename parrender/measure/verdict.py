"""What a study's numbers say, in one or two sentences computed from them.

Rules (``statistics`` defines the intervals):

* the **fastest** config is the one with the highest median speedup over the baseline; the verdict
  names it with its speedup and interval, and every other config whose FPS ratio to the fastest has
  an interval containing 1 as **within noise** of it;
* a config **loses** to the baseline when its speedup's interval lies wholly below 1; its reason
  comes from its own stage medians against the baseline's: when its slowest worker's draw exceeds
  the baseline's whole draw, the workers share the cores (each draws less but takes longer);
  otherwise compositing (composite + assemble) when it is at least ``COMPOSITE_SHARE`` of the
  frame; otherwise the stage that grew most over the baseline's;
* ``simplest_within_noise``: ``tune``'s pick, the simplest config within noise of the fastest.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from parrender.measure.statistics import Estimate, SettingFigures, fps_ratio

COMPOSITE_SHARE = 0.2
"""Compositing at or above this share of the frame is named as a loss's reason."""
REASON_STAGES = ("cull", "draw", "readback", "sync", "composite", "assemble", "upscale")
STAGE_NAMES = {"sync": "sync wait (messaging)", "assemble": "tile assembly", "composite": "compositing"}


@dataclass(frozen=True)
class Contender:
    """One config of a study as the verdict reads it."""

    name: str
    workers: int
    figures: SettingFigures
    rounds_ms: tuple  # per round, the frames' times in ms (None: not measured)
    stages_ms: dict  # stage -> median ms over the run's frames, "frame" included
    worker_draw_ms: tuple[float, ...] = ()  # each worker's median draw ms
    simplicity: tuple = ()  # sort key: smaller is simpler (tune: workers, balanced)


@dataclass
class Verdict:
    """The computed sentences and what they rest on."""

    sentences: list[str] = field(default_factory=list)
    fastest: str | None = None
    within_noise: list[str] = field(default_factory=list)
    losses: dict[str, str] = field(default_factory=dict)

    def text(self) -> str:
        """The sentences as one paragraph."""
        return " ".join(self.sentences)

    def to_json(self) -> dict:
        """Plain data for a JSON document."""
        return {
            "text": self.text(),
            "sentences": list(self.sentences),
            "fastest": self.fastest,
            "within_noise_of_fastest": list(self.within_noise),
            "losses": dict(self.losses),
        }


def _speedup(c: Contender, baseline: str) -> float:
    if c.name == baseline:
        return 1.0
    return c.figures.speedup.value if c.figures.speedup is not None else float("-inf")


def _ci(e: Estimate, suffix: str = "x") -> str:
    if e.interval is None:
        return f"{e.value:.2f}{suffix} (no interval: one value)"
    i = e.interval
    return f"{e.value:.2f}{suffix} (95% CI {i.low:.2f}-{i.high:.2f}, over {i.n} {i.over})"


def loss_reason(c: Contender, base: Contender, cores: int | None = None) -> str:
    """Why ``c`` is slower than ``base``, from their stage medians (see the module docstring)."""
    frame = c.stages_ms.get("frame") or 0.0
    base_draw = base.stages_ms.get("draw") or 0.0
    slowest_draw = max(c.worker_draw_ms, default=c.stages_ms.get("draw") or 0.0)
    if c.workers > 1 and base_draw > 0 and slowest_draw > base_draw:
        share = f" ({c.workers} workers on {cores} cores)" if cores else ""
        return (
            f"each worker's draw ({slowest_draw:.1f} ms, slowest) takes longer than {base.name}'s whole draw "
            f"({base_draw:.1f} ms): the workers share the cores{share}"
        )
    compositing = (c.stages_ms.get("composite") or 0.0) + (c.stages_ms.get("assemble") or 0.0)
    if frame > 0 and compositing / frame >= COMPOSITE_SHARE:
        return f"compositing is {compositing / frame * 100:.0f}% of the frame ({compositing:.1f} of {frame:.1f} ms)"
    grown = {
        s: (c.stages_ms.get(s) or 0.0) - (base.stages_ms.get(s) or 0.0)
        for s in REASON_STAGES
        if c.stages_ms.get(s) is not None
    }
    if grown:
        stage = max(grown, key=grown.get)
        if grown[stage] > 0:
            return (
                f"its {STAGE_NAMES.get(stage, stage)} grew most: {c.stages_ms[stage]:.1f} ms against "
                f"{base.stages_ms.get(stage) or 0.0:.1f} ms in {base.name}"
            )
    base_frame = base.stages_ms.get("frame") or 0.0
    return f"its frame takes {frame:.1f} ms against {base_frame:.1f} ms, outside the measured stages"


def within_noise_of(fastest: Contender, others: list[Contender]) -> list[Contender]:
    """The configs whose FPS ratio to ``fastest`` has an interval containing 1."""
    out = []
    for c in others:
        if c is fastest:
            continue
        ratio = fps_ratio(list(c.rounds_ms), list(fastest.rounds_ms))
        if ratio is not None and ratio.within_noise_of(1.0):
            out.append(c)
    return out


def compare_verdict(contenders: list[Contender], baseline: str, cores: int | None = None) -> Verdict:
    """The verdict of a comparison of ``contenders`` (the baseline among them)."""
    measured = [c for c in contenders if c.figures.fps is not None]
    verdict = Verdict()
    base = next((c for c in measured if c.name == baseline), None)
    if base is None or len(measured) < 2:
        verdict.sentences.append(
            f"Nothing to compare: {baseline} and at least one other config must both be measured."
        )
        return verdict
    fastest = max(measured, key=lambda c: (_speedup(c, baseline), c.name == baseline))
    verdict.fastest = fastest.name
    close = within_noise_of(fastest, measured)
    verdict.within_noise = [c.name for c in close]
    if fastest is base:
        first = f"{baseline} is the fastest: no config is faster than it"
    else:
        beyond = fastest.figures.speedup is not None and fastest.figures.speedup.low > 1.0
        first = f"{fastest.name} is the fastest: {_ci(fastest.figures.speedup, 'x ' + baseline)}" + (
            "" if beyond else f", within noise of {baseline}"
        )
        if not beyond:
            close = [c for c in close if c is not base]
    if close:
        first += "; within noise of it: " + ", ".join(
            f"{c.name}" + (f" at {_ci(c.figures.speedup)}" if c.figures.speedup is not None else "")
            for c in close
        )
    verdict.sentences.append(first + ".")
    losers = [
        c
        for c in measured
        if c is not base and c.figures.speedup is not None and c.figures.speedup.high < 1.0
    ]
    reasons = []
    for c in losers:
        why = loss_reason(c, base, cores)
        verdict.losses[c.name] = why
        reasons.append(f"{c.name} at {_ci(c.figures.speedup)}: {why}")
    if reasons:
        verdict.sentences.append(f"Slower than {baseline} beyond noise: " + "; ".join(reasons) + ".")
    return verdict


def simplest_within_noise(contenders: list[Contender], baseline: str) -> tuple[Contender | None, Verdict]:
    """``tune``'s pick: the fastest when it is faster beyond noise than every simpler config, else
    the simplest config within noise of the fastest (``Contender.simplicity``); with its verdict."""
    measured = [
        c for c in contenders if c.figures.fps is not None and (c.name == baseline or c.figures.speedup)
    ]
    verdict = Verdict()
    if not measured:
        return None, verdict
    fastest = max(measured, key=lambda c: (_speedup(c, baseline), [-k for k in c.simplicity]))
    close = within_noise_of(fastest, measured)
    pick = min([fastest, *close], key=lambda c: c.simplicity)
    verdict.fastest = fastest.name
    verdict.within_noise = [c.name for c in close]
    speed = "1.00x" if fastest.name == baseline else _ci(fastest.figures.speedup)
    if pick is fastest:
        verdict.sentences.append(
            f"{fastest.name} is the fastest ({speed} {baseline})"
            + (
                "; no simpler config is within noise of it."
                if close
                else ", beyond noise of every other candidate."
            )
        )
    else:
        verdict.sentences.append(
            f"{fastest.name} is the fastest ({speed} {baseline}) but not beyond noise of {pick.name}, "
            f"the simplest config within noise of it, which is recommended instead."
        )
    return pick, verdict


FRAME_STAGES = ("cull", "draw", "readback", "sync", "composite", "assemble", "upscale")


def largest_stage(stages_ms: dict, stages=FRAME_STAGES) -> tuple[str, float] | None:
    """The stage of ``stages`` with the largest median and its share of the median frame (None: no frame)."""
    frame = stages_ms.get("frame") or 0.0
    shares = {s: (stages_ms.get(s) or 0.0) / frame for s in stages if frame > 0}
    if not shares:
        return None
    stage = max(shares, key=shares.get)
    return stage, shares[stage]


def bench_verdict(
    name: str,
    figures: SettingFigures,
    stages_ms: dict,
    baseline_text: str | None = None,
    stages=FRAME_STAGES,
) -> Verdict:
    """The verdict of one bench run: its FPS with the interval, the stage of ``stages`` that takes
    most of its frame (a cluster run names its own stages), and the change against a baseline where
    one was given (``baseline.BaselineCheck.text``)."""
    verdict = Verdict(fastest=name)
    if figures.fps is None:
        verdict.sentences.append(f"{name}: no frames measured.")
        return verdict
    first = f"{name} renders at {_ci(figures.fps, ' FPS')}"
    stage = largest_stage(stages_ms, stages)
    if stage is not None:
        first += f"; {STAGE_NAMES.get(stage[0], stage[0])} takes {stage[1] * 100:.0f}% of its median frame"
    verdict.sentences.append(first + ".")
    if baseline_text:
        verdict.sentences.append(baseline_text[0].upper() + baseline_text[1:] + ".")
    return verdict
