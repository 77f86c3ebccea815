"""``geoworld sft`` and ``geoworld grl``: train the world model on a run's cached features.

Both resume after a kill (rerun the same command), skip when up to date (``--force`` retrains
from scratch), and scale out with torchrun (``--batch-size`` stays the global batch)::

    GEOWORLD_RUN=RUN torchrun --standalone --nproc-per-node N -m geoworld_cli sft ...

Give the run folder through ``GEOWORLD_RUN`` there: torchrun's own argument parser claims
``--run`` (a prefix of its ``--run-path``) even after ``-m geoworld_cli``. Library imports
happen inside the commands.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Any

import typer

from geoworld_cli.cli.common import (
    DEFAULT_RUN,
    ConfigOpt,
    ForceOpt,
    FromOpt,
    JsonOpt,
    RunOpt,
    console,
    handle_errors,
    is_quiet,
    lit,
    open_run,
    print_json,
    report_skip,
)
from geoworld_cli.cli.stagelog import stage_log


def register(app: typer.Typer) -> None:
    app.command("sft")(sft)
    app.command("grl")(grl)


# ------------------------------------------------------------------ shared options
LrOpt = Annotated[float | None, typer.Option("--lr", help="Peak learning rate (constant phase).")]
StartLrOpt = Annotated[
    float | None, typer.Option("--start-lr", help="Learning rate at the start of the warmup.")
]
FinalLrOpt = Annotated[
    float | None, typer.Option("--final-lr", help="Learning rate at the end of the decay.")
]
WarmupOpt = Annotated[
    int | None, typer.Option("--warmup-steps", help="Linear warmup steps (start-lr -> lr).")
]
ConstantOpt = Annotated[int | None, typer.Option("--constant-steps", help="Steps at the peak lr.")]
DecayOpt = Annotated[
    int | None, typer.Option("--decay-steps", help="Linear decay steps (lr -> final-lr).")
]
BatchOpt = Annotated[
    int | None,
    typer.Option("--batch-size", help="Global batch size (split over torchrun processes)."),
]
MaxStepsOpt = Annotated[
    int | None,
    typer.Option(
        "--max-steps",
        help="Train for this many steps; the warmup/constant/decay phases are rescaled to it.",
    ),
]
SeedOpt = Annotated[
    int | None, typer.Option("--seed", help="Seed of initialisation and batch sampling.")
]
ValSeedOpt = Annotated[
    int | None,
    typer.Option(
        "--val-seed",
        help="Seed of the held-out validation videos (the same for every --seed, so runs of "
        "all seeds validate, and `geoworld plan --split val` plans, on the same videos).",
    ),
]
ValFracOpt = Annotated[
    float | None,
    typer.Option("--val-fraction", help="Fraction of training videos held out for validation."),
]
CkptOpt = Annotated[
    int | None, typer.Option("--checkpoint-every", help="Write a checkpoint every N steps.")
]
LogOpt = Annotated[
    int | None, typer.Option("--log-every", help="Append a metrics.jsonl line every N steps.")
]
WdOpt = Annotated[
    float | None,
    typer.Option("--weight-decay", help="AdamW weight decay (not on biases, norms, log c)."),
]
ClipOpt = Annotated[
    float | None, typer.Option("--grad-clip", help="Gradient-norm clip (0 disables it).")
]
DeviceOpt = Annotated[
    str | None,
    typer.Option("--device", help="auto (CUDA when available), cpu or cuda."),
]
AmpOpt = Annotated[
    bool | None,
    typer.Option(
        "--amp/--no-amp",
        help="bf16 autocast on CUDA (the geometry's maps and distances stay float32).",
    ),
]
RetryOpt = Annotated[
    int | None,
    typer.Option(
        "--nonfinite-retries",
        help="Restarts from the last checkpoint after a NaN/inf loss before giving up.",
    ),
]
PredWOpt = Annotated[
    float | None,
    typer.Option(
        "--predictive-weight",
        help="Weight of InfoNCE on (prediction, target) pairs, in-batch negatives (0 = off).",
    ),
]
InstWOpt = Annotated[
    float | None,
    typer.Option(
        "--instance-weight",
        help="Weight of InfoNCE on (online, EMA) encodings of each observation (0 = off).",
    ),
]
VarWOpt = Annotated[
    float | None,
    typer.Option("--variance-weight", help="Weight of the per-dimension variance floor."),
]
TempOpt = Annotated[
    float | None, typer.Option("--temperature", help="InfoNCE temperature (distance units).")
]
ProgressOpt = Annotated[
    bool, typer.Option("--progress/--no-progress", help="Show a progress bar on stderr.")
]
TensorBoardOpt = Annotated[
    bool | None,
    typer.Option(
        "--tensorboard",
        help="Also write TensorBoard event files of the logged scalars to RUN/<stage>/tensorboard "
        "(needs the optional extra: pip install 'geoworld[tensorboard]').",
    ),
]


def curve_options(tensorboard: bool):
    """Ask the training stage to write TensorBoard events too (``--tensorboard``)."""
    import contextlib

    from geoworld_cli.analysis.curves import TENSORBOARD_ENV

    if not tensorboard:
        return contextlib.nullcontext()
    return _env(TENSORBOARD_ENV, "1")


def _env(name: str, value: str):
    import contextlib

    @contextlib.contextmanager
    def scoped():
        old = os.environ.get(name)
        os.environ[name] = value
        try:
            yield
        finally:
            if old is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = old

    return scoped()


def _common(**values: Any) -> dict[str, Any]:
    return {k: v for k, v in values.items() if v is not None}


def _is_main_process() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


def _print_summary(result: Any, run: Any, as_json: bool) -> None:
    from geoworld_cli.cli.tables import summary_table
    from geoworld_cli.run.artifacts import CURVES_FILE

    if not _is_main_process():
        return
    if as_json:
        print_json(result.to_dict())
        return

    def fmt(value: Any, spec: str = ".4f") -> str:
        return "-" if value is None else format(value, spec)

    train = result.summary.get("training", {})
    data = result.summary.get("data", {})
    table = summary_table(lit(f"{result.stage} — run {run}"))
    table.add_column("quantity")
    table.add_column("value", justify="right")
    rows = [
        ("steps", str(result.steps)),
        ("epochs", fmt(train.get("epochs"), ".2f")),
        ("train windows / videos", f"{data.get('train_windows')} / {data.get('train_videos')}"),
        ("final train loss", fmt(result.final_train_loss)),
        ("final val loss", fmt(result.final_val_loss)),
        ("best val loss", fmt(train.get("best_val_loss"))),
        ("curvature c", fmt(result.curvature)),
        ("target spread", fmt(result.target_spread)),
        ("samples/s", fmt(result.samples_per_s, ".1f")),
        ("wall time", "-" if result.wall_s is None else f"{result.wall_s:.1f} s"),
        (
            "resumed from step",
            "-" if train.get("resumed_from") is None else str(train["resumed_from"]),
        ),
        ("checkpoint", result.checkpoint),
        ("curves", str(Path(result.checkpoint).with_name(CURVES_FILE))),
    ]
    for name, value in rows:
        table.add_row(name, value)
    console.print(table)


# ---------------------------------------------------------------------------- sft
@handle_errors
def sft(
    run: RunOpt = DEFAULT_RUN,
    from_run: FromOpt = None,
    config: ConfigOpt = None,
    geometry: Annotated[
        str | None,
        typer.Option(
            "--geometry",
            help="hyperbolic (Poincaré ball, GeoWorld) or euclidean (the V-JEPA 2 baseline).",
        ),
    ] = None,
    preset: Annotated[
        str | None,
        typer.Option("--preset", help="Model size: tiny, small, base or paper (~300M)."),
    ] = None,
    lam: Annotated[
        float | None,
        typer.Option("--lambda", help="λ: weight of teacher forcing vs the 2-step rollout."),
    ] = None,
    window: Annotated[
        int | None, typer.Option("--window", help="Steps per sampled training window.")
    ] = None,
    curvature: Annotated[
        float | None, typer.Option("--curvature", help="Initial curvature c of the ball.")
    ] = None,
    learn_curvature: Annotated[
        bool | None,
        typer.Option("--learn-curvature/--fixed-curvature", help="Learn c or keep it fixed."),
    ] = None,
    ema_decay: Annotated[
        float | None, typer.Option("--ema-decay", help="EMA decay of the target projection.")
    ] = None,
    dropout: Annotated[float | None, typer.Option("--dropout", help="Predictor dropout.")] = None,
    predictive_weight: PredWOpt = None,
    instance_weight: InstWOpt = None,
    variance_weight: VarWOpt = None,
    temperature: TempOpt = None,
    lr: LrOpt = None,
    start_lr: StartLrOpt = None,
    final_lr: FinalLrOpt = None,
    warmup_steps: WarmupOpt = None,
    constant_steps: ConstantOpt = None,
    decay_steps: DecayOpt = None,
    batch_size: BatchOpt = None,
    max_steps: MaxStepsOpt = None,
    seed: SeedOpt = None,
    val_fraction: ValFracOpt = None,
    checkpoint_every: CkptOpt = None,
    log_every: LogOpt = None,
    weight_decay: WdOpt = None,
    grad_clip: ClipOpt = None,
    device: DeviceOpt = None,
    amp: AmpOpt = None,
    nonfinite_retries: RetryOpt = None,
    progress: ProgressOpt = True,
    tensorboard: TensorBoardOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    objective: Annotated[
        str | None,
        typer.Option(
            "--objective",
            help="paper (the default: fixed exp0 projection, only c learnable, "
            "non-contrastive; it plans better on validation episodes) or anticollapse "
            "(trainable projection + InfoNCE terms).",
        ),
    ] = None,
    val_seed: ValSeedOpt = None,
) -> None:
    """Supervised fine-tuning (teacher forcing + 2-step rollout) on the run's features.

    Writes RUN/sft/{model.safetensors, trainer_state.safetensors, metrics.jsonl, summary.json};
    rerun after a kill to resume from the last checkpoint.
    """
    from geoworld_cli.config import build_config, load_recipe, recipe_section
    from geoworld_cli.training.sft import SFTConfig, run_sft

    recipe = load_recipe(config)
    source = str(config) if config else "config"
    cfg = build_config(
        SFTConfig,
        recipe_section(recipe, "sft", source),
        _common(
            objective=objective,
            val_seed=val_seed,
            geometry=geometry,
            preset=preset,
            lam=lam,
            window=window,
            curvature=curvature,
            learn_curvature=learn_curvature,
            ema_decay=ema_decay,
            dropout=dropout,
            predictive_weight=predictive_weight,
            instance_weight=instance_weight,
            variance_weight=variance_weight,
            temperature=temperature,
            lr=lr,
            start_lr=start_lr,
            final_lr=final_lr,
            warmup_steps=warmup_steps,
            constant_steps=constant_steps,
            decay_steps=decay_steps,
            batch_size=batch_size,
            max_steps=max_steps,
            seed=seed,
            val_fraction=val_fraction,
            checkpoint_every=checkpoint_every,
            log_every=log_every,
            weight_decay=weight_decay,
            grad_clip=grad_clip,
            device=device,
            amp=amp,
            nonfinite_retries=nonfinite_retries,
        ),
        source=source,
        section="sft",
    )
    rd = open_run(run, from_run)
    with stage_log(rd.path("sft", "sft.log")), curve_options(tensorboard):
        result = run_sft(rd, cfg, force=force, progress=progress and not is_quiet())
        if _is_main_process():
            report_skip(result_outcome(result), as_json)
        _print_summary(result, run, as_json)


def result_outcome(result: Any) -> Any:
    """What ``report_skip`` reads (``skipped`` and ``key``) from a stage result."""
    from types import SimpleNamespace

    return SimpleNamespace(skipped=result.skipped, key=result.stage)


# ---------------------------------------------------------------------------- grl
@handle_errors
def grl(
    run: RunOpt = DEFAULT_RUN,
    from_run: FromOpt = None,
    config: ConfigOpt = None,
    gamma: Annotated[
        float | None, typer.Option("--gamma", help="Discount γ of the multi-step rollout loss.")
    ] = None,
    beta: Annotated[
        float | None, typer.Option("--beta", help="β: weight of the triangle regulariser.")
    ] = None,
    triangle: Annotated[
        str | None,
        typer.Option(
            "--triangle",
            help="slack (geodesic slack, default) or hinge (the paper's literal form, which is "
            "0 for any metric).",
        ),
    ] = None,
    horizon: Annotated[
        int | None, typer.Option("--horizon", help="Longest training episode, in steps.")
    ] = None,
    min_horizon: Annotated[
        int | None, typer.Option("--min-horizon", help="Shortest training episode, in steps.")
    ] = None,
    predictive_weight: PredWOpt = None,
    instance_weight: InstWOpt = None,
    variance_weight: VarWOpt = None,
    temperature: TempOpt = None,
    lr: LrOpt = None,
    start_lr: StartLrOpt = None,
    final_lr: FinalLrOpt = None,
    warmup_steps: WarmupOpt = None,
    constant_steps: ConstantOpt = None,
    decay_steps: DecayOpt = None,
    batch_size: BatchOpt = None,
    max_steps: MaxStepsOpt = None,
    seed: SeedOpt = None,
    val_fraction: ValFracOpt = None,
    checkpoint_every: CkptOpt = None,
    log_every: LogOpt = None,
    weight_decay: WdOpt = None,
    grad_clip: ClipOpt = None,
    device: DeviceOpt = None,
    amp: AmpOpt = None,
    nonfinite_retries: RetryOpt = None,
    progress: ProgressOpt = True,
    tensorboard: TensorBoardOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    objective: Annotated[
        str | None,
        typer.Option(
            "--objective",
            help="paper (predictor only, non-contrastive) or anticollapse; default: the "
            "objective of the SFT checkpoint.",
        ),
    ] = None,
    val_seed: ValSeedOpt = None,
    negatives: Annotated[
        int | None,
        typer.Option(
            "--negatives",
            help="Corrupted action sequences per episode for a sequence-level InfoNCE on the "
            "final energy (0 = off; anticollapse objective only).",
        ),
    ] = None,
    negative_weight: Annotated[
        float | None,
        typer.Option("--negative-weight", help="Weight of the sequence-level InfoNCE (1.0)."),
    ] = None,
) -> None:
    """Geometric RL: refine the SFT model with discounted rollout distances + triangle term.

    Starts from RUN/sft/model.safetensors (of --run, or of --from); writes RUN/grl/.
    """
    from geoworld_cli.config import build_config, load_recipe, recipe_section
    from geoworld_cli.training.grl import GRLConfig, run_grl

    recipe = load_recipe(config)
    source = str(config) if config else "config"
    cfg = build_config(
        GRLConfig,
        recipe_section(recipe, "grl", source),
        _common(
            objective=objective,
            val_seed=val_seed,
            negatives=negatives,
            negative_weight=negative_weight,
            gamma=gamma,
            beta=beta,
            triangle=triangle,
            horizon=horizon,
            min_horizon=min_horizon,
            predictive_weight=predictive_weight,
            instance_weight=instance_weight,
            variance_weight=variance_weight,
            temperature=temperature,
            lr=lr,
            start_lr=start_lr,
            final_lr=final_lr,
            warmup_steps=warmup_steps,
            constant_steps=constant_steps,
            decay_steps=decay_steps,
            batch_size=batch_size,
            max_steps=max_steps,
            seed=seed,
            val_fraction=val_fraction,
            checkpoint_every=checkpoint_every,
            log_every=log_every,
            weight_decay=weight_decay,
            grad_clip=grad_clip,
            device=device,
            amp=amp,
            nonfinite_retries=nonfinite_retries,
        ),
        source=source,
        section="grl",
    )
    rd = open_run(run, from_run)
    with stage_log(rd.path("grl", "grl.log")), curve_options(tensorboard):
        result = run_grl(rd, cfg, force=force, progress=progress and not is_quiet())
        if _is_main_process():
            report_skip(result_outcome(result), as_json)
        _print_summary(result, run, as_json)
