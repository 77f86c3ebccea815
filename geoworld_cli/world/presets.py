"""Configuration of ``geoworld synth``: the :class:`SynthConfig` dataclass, presets, difficulty.

Presets (a preset fills every option; options given in a recipe or on the command line override
it). Sizes are square frames in pixels, durations seconds:

========== ===== ===== ====== ===== ==== ===== =========== ==========================
preset     tasks steps videos slots fps  size  step s      gap s
========== ===== ===== ====== ===== ==== ===== =========== ==========================
test       3     4     8      4     6    56    0.6-1.0     0.2-0.5
demo       6     6     30     6     8    64    0.75-1.5    0.25-0.75
benchmark  12    8     100    6     10   96    0.75-1.5    0.25-0.75
========== ===== ===== ====== ===== ==== ===== =========== ==========================

``steps`` is the *expected* number of steps of a video (``--steps-per-task``): the grammar adds
sub-procedures until the expected expansion length reaches it, so videos of one task have about
steps-1 .. steps+2 steps. ``videos`` is per task; 30 % of each task's videos are test videos.

Difficulty (``--difficulty``) sets the nuisance and the grammar mix (:data:`DIFFICULTIES`):

================== ====== ====== ====== ============================================
parameter          easy   medium hard   meaning
================== ====== ====== ====== ============================================
jitter             0      1      2      camera shake amplitude, pixels per 64 px
distractors        0      2      4      small moving objects that are not state
occluder_prob      0      0.5    1      chance that an occluding band sweeps by
occluder_alpha     0      0.5    0.8    its opacity
palette_jitter     0.03   0.06   0.10   per-video RGB shift of every colour
texture            0.02   0.05   0.08   background texture amplitude
brightness         0.03   0.08   0.12   per-video lighting change (fraction)
initial_variation  no     yes    yes    per-video random shapes/colours/fill/lift of
                                        the objects present at the start
hide_weight        0.5    1      2      weight of sub-procedures whose effects are
                                        later overwritten, covered or removed
branch_weight      0.5    1      1.5    weight of alternative / reorderable steps
share              0.5    0.6    0.7    chance to reuse a step another task uses
clutter            0      0.5    0.7    chance that a slot the procedure never needs
                                        empty holds a random object (per video)
================== ====== ====== ====== ============================================

Realistic nuisance (``--nuisance LEVEL``, LEVEL in [0, 1], :mod:`.nuisance`) adds, on top of
the difficulty's, per-video background and clutter, lighting and colour, camera zoom /
rotation / offset with drift, foreground occluders, per-video glyph appearance and state-like
distractors, all scaled by LEVEL. 0 is the clean rendering of releases before (byte for byte,
and left out of the dataset's hash); stand-in videos default to :data:`STAND_IN_NUISANCE`, the
level calibrated against the real benchmark's retrieval row, the procedural world to 0.

With the default (``demo``, ``medium``) the start and goal frames do not determine the steps:
``difficulty.py`` measures it (ambiguous (start, goal) state pairs; oracle vs. true-state
retrieval success rate).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from geoworld_cli.config import build_config, check, check_between, check_seed, setting
from geoworld_cli.errors import ConfigError
from geoworld_cli.world.world import MAX_ORDER_MARKS

Layout = Literal["crosstask", "coin"]
PresetName = Literal["test", "demo", "benchmark"]
DifficultyName = Literal["easy", "medium", "hard"]

#: Keys that do not change the dataset (left out of its config hash).
NON_CONTENT_KEYS = ("out", "workers")
#: Keys added since datasets were first hashed, with the value that leaves a dataset as it was
#: (left out of its hash and of world.json at that value, so older folders stay up to date).
NEUTRAL_KEYS = {"order_marks": 0, "hierarchy": 1, "nuisance": 0.0}
#: The nuisance level of stand-in videos (``--from-annotations``) when ``--nuisance`` is not
#: given: calibrated on CrossTask validation episodes of training videos so that Retrieval
#: plans near the real benchmark's published row 8.05 / 3.95 SR at T = 3 / 4 (docs/RESULTS.md,
#: "Calibrated stand-in"): on val of the full training split 7.71 / 3.84 without order marks
#: and 9.6 / 4.8 with the default board below (a 1,200-video subset gave 5.83 / 2.76 at 0.5
#: and 8.63 / 4.89 at 0.4).
#: The procedural world's default stays 0 (its difficulty levels already set its nuisance).
STAND_IN_NUISANCE = 0.5
#: The order-mark board of stand-in videos when ``--order-marks`` is not given: the last 6
#: steps show on the goal frame, as in the procedural presets (the order-visible world).
#: Chosen on the same validation episodes: with it the learned sequence model plans at 35.3 /
#: 23.5 SR (the published model-free neighbourhood, PDPP 37.20 / 21.48), without it at 19.9 /
#: 10.3, and E[1/n] (the cap of an order-blind energy) is 82.4 / 70.0 against 43.0 / 13.1.
#: The procedural world's default stays 0.
STAND_IN_ORDER_MARKS = 6
#: The stand-in's defaults of the settings whose default depends on --from-annotations.
STAND_IN_DEFAULTS = {"nuisance": STAND_IN_NUISANCE, "order_marks": STAND_IN_ORDER_MARKS}
#: Frame sizes whose videos decord 0.6 opens but cannot batch-decode (``get_batch`` fails with
#: "DECORDArrayCopyFromTo: The size must exactly match"); measured over every even size 16..256.
DECORD_BAD_SIZES = (16, 24, 48, 72)


@dataclass(frozen=True)
class DifficultyParams:
    """Nuisance and grammar-mix parameters of one difficulty level (see module table)."""

    jitter: float
    distractors: int
    occluder_prob: float
    occluder_alpha: float
    palette_jitter: float
    texture: float
    brightness: float
    initial_variation: bool
    hide_weight: float
    branch_weight: float
    share: float
    clutter: float
    p_optional: float = 0.5


DIFFICULTIES: dict[str, DifficultyParams] = {
    "easy": DifficultyParams(0.0, 0, 0.0, 0.0, 0.03, 0.02, 0.03, False, 0.5, 0.5, 0.5, 0.0),
    "medium": DifficultyParams(1.0, 2, 0.5, 0.5, 0.06, 0.05, 0.08, True, 1.0, 1.0, 0.6, 0.5),
    "hard": DifficultyParams(2.0, 4, 1.0, 0.8, 0.10, 0.08, 0.12, True, 2.0, 1.5, 0.7, 0.7),
}


@dataclass
class SynthConfig:
    """Everything that defines a synthetic dataset (``geoworld synth`` options).

    Procedural mode uses tasks .. gap_seconds; ``from_annotations`` switches to stand-in mode
    (real tasks, steps and relative timing from CrossTask / COIN annotation files, times
    multiplied by ``time_scale``; ``max_videos`` renders a subset, round-robin over tasks).
    """

    out: Path | None = setting(
        None, "Dataset folder to write (created; resumed if it holds the same config)."
    )
    layout: Layout = setting(
        "crosstask",
        "File layout: crosstask or coin (the real formats, so the same readers load it). With "
        "--from-annotations: the input's format.",
    )
    preset: PresetName = setting(
        "demo",
        "test (seconds), demo (the default; under a minute) or benchmark: fills every option "
        "below; given options override it.",
    )
    tasks: int = setting(6, "Number of tasks.")
    steps_per_task: int = setting(
        6,
        "Expected number of steps of a video (the grammar grows until its expected expansion "
        "reaches it).",
    )
    videos_per_task: int = setting(30, "Videos generated per task.")
    slots: int = setting(6, "Object slots in the scene (2..9).")
    fps: int = setting(8, "Frames per second.")
    size: int = setting(64, "Frame width = height in pixels (even).")
    seed: int = setting(0, "Seed: same seed and options, same dataset.")
    difficulty: DifficultyName = setting(
        "medium",
        "easy, medium (default) or hard: nuisance (camera jitter, distractors, occlusion, "
        "palette) and how often step effects are hidden or steps branch.",
    )
    test_fraction: float = setting(0.3, "Fraction of each task's videos in the test split.")
    step_seconds: tuple[float, float] = setting(
        (0.75, 1.5), "MIN MAX duration of a step in seconds."
    )
    gap_seconds: tuple[float, float] = setting(
        (0.25, 0.75), "MIN MAX idle gap between steps in seconds."
    )
    crf: int = setting(20, "x264 quality (lower = better, bigger files).")
    workers: int = setting(
        1,
        "Processes that render videos (0 = one per CPU; the output does not depend on it).",
    )
    from_annotations: Path | None = setting(
        None,
        "Render stand-in videos for real annotations: a CrossTask folder (tasks_primary.txt, "
        "videos.csv, annotations/) or a COIN JSON file / folder holding COIN.json.",
    )
    time_scale: float = setting(
        0.1,
        "With --from-annotations: multiply every time by this (a 3-minute video becomes "
        "18 s at 0.1).",
    )
    order_marks: int | None = setting(
        None,
        "Order-visible world: the last K steps each leave a mark (which operation, on which "
        "slot) on a board along the top of the frame, so a goal frame shows the order of its "
        "last K steps. 0 = today's world, where steps on different slots commute and the goal "
        "hides their order; K >= T makes the order of a T-step episode visible. Default: "
        f"{STAND_IN_ORDER_MARKS} with --from-annotations (the calibrated stand-in), 0 otherwise.",
    )
    hierarchy: int = setting(
        1,
        "How tree-like the procedural world's true states are: 0 flat (each task one bag of "
        "steps in any order), 1 (default) today's world (families sharing a prefix), 2..3 "
        "deeper trees of chained sub-goals; synth reports the Gromov delta of each.",
    )
    nuisance: float | None = setting(
        None,
        "Realistic per-video nuisance, 0..1 (one knob for background and clutter, lighting "
        "and colour, camera zoom / rotation / offset with drift, foreground occluders, each "
        "step's glyph varying per video, state-like distractors). 0 = the clean rendering of "
        f"releases before, byte for byte. Default: {STAND_IN_NUISANCE} with --from-annotations "
        "(calibrated: retrieval plans near the real benchmark's), 0 otherwise.",
    )
    max_videos: int | None = setting(
        None,
        "With --from-annotations: render only this many videos, round-robin over tasks (train "
        "and test alternate).",
    )

    def validate(self) -> None:
        if self.out is None:
            raise ConfigError("missing out: pass --out DIR (the dataset folder to write)")
        check(1 <= self.tasks <= 99, "tasks", self.tasks, "an integer in 1..99")
        check(1 <= self.steps_per_task <= 30, "steps_per_task", self.steps_per_task, "1..30")
        check(1 <= self.videos_per_task <= 9999, "videos_per_task", self.videos_per_task, "1..9999")
        check(2 <= self.slots <= 9, "slots", self.slots, "an integer in 2..9")
        check(1 <= self.fps <= 60, "fps", self.fps, "an integer in 1..60")
        check(
            16 <= self.size <= 512 and self.size % 2 == 0,
            "size",
            self.size,
            "an even number of pixels in 16..512 (H.264 yuv420p needs even sizes)",
        )
        check(
            self.size not in DECORD_BAD_SIZES,
            "size",
            self.size,
            f"a size other than {DECORD_BAD_SIZES} (decord 0.6 cannot batch-decode those widths)",
        )
        check(0.0 <= self.test_fraction < 1.0, "test_fraction", self.test_fraction, "in [0, 1)")
        for key in ("step_seconds", "gap_seconds"):
            lo, hi = getattr(self, key)
            check(0 < lo <= hi <= 60, key, (lo, hi), "two durations 0 < min <= max <= 60 s")
        lo = self.step_seconds[0]
        check(lo * self.fps >= 2, "step_seconds", self.step_seconds, "steps of >= 2 frames")
        check(0 <= self.crf <= 51, "crf", self.crf, "an x264 CRF in 0..51")
        check(0 <= self.workers <= 64, "workers", self.workers, "0 (one per CPU) .. 64")
        check(0 < self.time_scale <= 10, "time_scale", self.time_scale, "in (0, 10]")
        check(
            self.order_marks is None
            or (
                isinstance(self.order_marks, int)
                and not isinstance(self.order_marks, bool)
                and 0 <= self.order_marks <= MAX_ORDER_MARKS
            ),
            "order_marks",
            self.order_marks,
            f"an integer in 0..{MAX_ORDER_MARKS} (0 = no order marks)",
        )
        check(self.hierarchy in (0, 1, 2, 3), "hierarchy", self.hierarchy, "0, 1, 2 or 3")
        check(
            self.nuisance is None
            or (
                isinstance(self.nuisance, (int, float))
                and not isinstance(self.nuisance, bool)
                and 0.0 <= self.nuisance <= 1.0
            ),
            "nuisance",
            self.nuisance,
            "a level in [0, 1] (0 = clean rendering)",
        )
        check(
            self.max_videos is None or self.max_videos >= 1,
            "max_videos",
            self.max_videos,
            "a positive number of videos",
        )
        if self.max_videos is not None:
            check_between(self.max_videos, "max_videos", 1, 10_000_000)
        check_seed(self.seed)

    @property
    def difficulty_params(self) -> DifficultyParams:
        return DIFFICULTIES[self.difficulty]

    def _rendered(self, key: str) -> Any:
        """``key``'s value, else its stand-in default (:data:`STAND_IN_DEFAULTS`) for a stand-in
        and its neutral value (:data:`NEUTRAL_KEYS`) for the procedural world."""
        value = getattr(self, key)
        if value is not None:
            return value
        return STAND_IN_DEFAULTS[key] if self.from_annotations is not None else NEUTRAL_KEYS[key]

    @property
    def nuisance_level(self) -> float:
        """The nuisance level rendered (``nuisance`` or its default)."""
        return float(self._rendered("nuisance"))

    @property
    def order_mark_count(self) -> int:
        """The order marks rendered (``order_marks`` or its default)."""
        return int(self._rendered("order_marks"))


PRESETS: dict[str, dict[str, Any]] = {
    "test": {
        "tasks": 3,
        "steps_per_task": 4,
        "videos_per_task": 8,
        "slots": 4,
        "fps": 6,
        "size": 56,
        "step_seconds": (0.6, 1.0),
        "gap_seconds": (0.2, 0.5),
    },
    "demo": {
        "tasks": 6,
        "steps_per_task": 6,
        "videos_per_task": 30,
        "slots": 6,
        "fps": 8,
        "size": 64,
        "step_seconds": (0.75, 1.5),
        "gap_seconds": (0.25, 0.75),
    },
    "benchmark": {
        "tasks": 12,
        "steps_per_task": 8,
        "videos_per_task": 100,
        "slots": 6,
        "fps": 10,
        "size": 96,
        "step_seconds": (0.75, 1.5),
        "gap_seconds": (0.25, 0.75),
    },
}


def content_values(cfg: SynthConfig) -> dict[str, Any]:
    """The JSON values of ``cfg`` that define the dataset's content: every option but
    :data:`NON_CONTENT_KEYS`, and the :data:`NEUTRAL_KEYS` only where they are not neutral
    (``nuisance`` and ``order_marks`` as rendered: a stand-in's defaults are recorded as their
    numbers)."""
    from geoworld_cli.run.fingerprint import to_jsonable

    values = {k: v for k, v in to_jsonable(cfg).items() if k not in NON_CONTENT_KEYS}
    values["nuisance"] = cfg.nuisance_level  # the level rendered, default resolved
    values["order_marks"] = cfg.order_mark_count
    for key, neutral in NEUTRAL_KEYS.items():
        if values.get(key) == neutral:
            values.pop(key)
    return values


def make_config(
    values: dict[str, Any] | None = None,
    overrides: dict[str, Any] | None = None,
    source: str = "config",
) -> SynthConfig:
    """A validated :class:`SynthConfig`: preset < recipe ``values`` < non-None ``overrides``.

    The preset is ``overrides["preset"]``, else ``values["preset"]``, else ``demo``.
    """
    values = dict(values or {})
    overrides = dict(overrides or {})
    preset = overrides.get("preset") or values.get("preset") or "demo"
    if preset not in PRESETS:
        raise ConfigError(
            f"preset: got {preset!r}, expected one of {', '.join(repr(p) for p in PRESETS)}"
        )
    merged = {**PRESETS[preset], **values, "preset": preset}
    return build_config(SynthConfig, merged, overrides, source=source, section="synth")
