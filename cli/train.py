"""``oodd-logs train``: learn the dynamics of normal episodes."""

from __future__ import annotations

import click

from oodd_logs.cli.logspec import INPUT_FILE, logspec_options
from oodd_logs.cli.output import console, err_console, print_json

_PRESETS = ["auto", "thesis-classic", "thesis-grid", "cpu-classic", "cpu-grid", "tiny"]


def _ratios(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[float, ...] | None:
    if value is None:
        return None
    try:
        out = tuple(float(v) for v in value.split(",") if v.strip())
    except ValueError:
        raise click.BadParameter(f"expected comma-separated numbers, got {value!r}") from None
    if not out or any(not 0 < r <= 1 for r in out):
        raise click.BadParameter("ratios must be in (0, 1]")
    return out


def _short_ratios(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[float, ...] | None:
    """As :func:`_ratios`, and ``none`` as ``()``: never use short ratios (stored as None below)."""
    if value is not None and value.strip().lower() == "none":
        return ()
    return _ratios(ctx, param, value)


@click.command()
@click.argument("train_files", nargs=-1, required=True, type=INPUT_FILE)
@click.option("--val", "val_files", multiple=True, required=True, type=INPUT_FILE,
              help="Validation log (repeat for several). Picks the checkpoint to keep.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Model artifact to write.")
@click.option("--preset", type=click.Choice(_PRESETS), default="auto", show_default=True,
              help="Starting settings; auto = cpu-grid for discrete observations, else cpu-classic.")
@click.option("--context-len", type=click.IntRange(min=0), help="C: always-visible steps per snippet.")
@click.option("--recon-len", type=click.IntRange(min=1), help="R: reconstruction steps per snippet.")
@click.option("--n-blocks", type=click.IntRange(min=1), help="L: gMLP blocks.")
@click.option("--d-model", type=click.IntRange(min=1), help="Model width.")
@click.option("--d-ffn", type=click.IntRange(min=2), help="FFN width (even).")
@click.option("--mask-ratios", callback=_ratios, help="Training masking ratios, comma-separated, e.g. 0.9.")
@click.option("--short-mask-ratios", callback=_short_ratios, help="Masking ratios used instead where the training dynamics are "
              "unstable (a deviation more than doubles across the window), comma-separated; 'none' = always "
              "--mask-ratios.")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), help="Learning rate.")
@click.option("--batch-size", type=click.IntRange(min=1), help="Snippets per step.")
@click.option("--epochs", type=click.IntRange(min=1), help="Passes over the training snippets.")
@click.option("--weight-decay", type=click.FloatRange(min=0), help="AdamW weight decay.")
@click.option("--early-stop-patience", type=click.IntRange(min=0),
              help="Stop after this many epochs without a better validation loss (0 = off).")
@click.option("--stride", type=click.IntRange(min=1), help="Steps between training snippet starts.")
@click.option("--val-stride", type=click.IntRange(min=1), help="Steps between validation snippet starts.")
@click.option("--max-epoch-snippets", type=click.IntRange(min=0),
              help="Training snippets per epoch, a fresh random subset each epoch (0 = all).")
@click.option("--hard-share", type=click.FloatRange(min=0, max=1, max_open=True),
              help="Share of each epoch's snippets taken as those with the largest loss when last trained on "
                   "(the rest drawn uniformly; 0 = uniform).")
@click.option("--actions/--no-actions", "use_actions", default=None, help="Use actions as inputs.")
@click.option("--mask-actions/--keep-actions", "mask_actions", default=None,
              help="Whether a masked step hides its action too (--keep-actions: actions are always visible).")
@click.option("--noise-weighting/--no-noise-weighting", "noise_weighting", default=None,
              help="Weight each state variable's error by the inverse of its own error level.")
@click.option("--linear-prior/--no-linear-prior", "linear_prior", default=None,
              help="Predict states as a linear one-step model from the last visible step plus the network's "
                   "correction, the network held to the training range (continuous states, visible actions).")
@click.option("--prior-features", type=click.Choice(["linear", "poly"]),
              help="The prior's regressors: linear, or poly (state, sin/cos, squares and their products, "
                   "each also times each action) for nonlinear physics.")
@click.option("--predicted-noise/--no-predicted-noise", "predicted_noise", default=None,
              help="The network also predicts each hidden state's error level; errors count against it "
                   "(continuous states).")
@click.option("--relative", "relative_features", multiple=True, metavar="NAME",
              help="State component the dynamics do not depend on the absolute value of (repeat; a name "
                   "such as 'cart position', or an index), read relative to the last context step. "
                   "Default: what the log declares or its environment is known for (CartPole's cart position).")
@click.option("--no-relative", is_flag=True, help="Read every state component as it is.")
@click.option("--seed", type=int, help="Seed of weights, shuffling and masks.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), help="Where to train (auto: cuda if available).")
@click.option("--num-threads", type=click.IntRange(min=0), help="torch CPU threads (0 = torch's default, also when not given).")
@click.option("--autocast/--no-autocast", default=None, help="bf16 autocast.")
@click.option("--grad-clip", type=click.FloatRange(min=0), help="Gradient-norm clip (0 = off).")
@click.option("--cosine-lr/--no-cosine-lr", default=None, help="Cosine learning-rate decay.")
@logspec_options
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout instead of a summary.")
@click.option("-q", "--quiet", is_flag=True, help="No per-epoch progress on stderr.")
@click.option("--force", is_flag=True,
              help="Write OUTPUT over an existing file that is not a model artifact (never over an input log).")
def train(train_files, val_files, output, preset, as_json, quiet, force, log_spec=None, **options) -> None:
    """Train a dynamics model on TRAIN_FILES (logs of normal episodes).

    Logs another tool recorded are read through a log spec (--state/--action/--rate/... or
    --spec FILE); the spec is stored in the model, so fit and scan read logs the same way.
    """
    from oodd_logs.io.fileio import MODEL, check_output
    from oodd_logs.train.loop import train_from_files

    err = err_console()
    inputs = [*train_files, *val_files]
    check_output(output, MODEL, inputs=inputs, force=force)  # before the training, not after it
    # On the command line 0 means "off" for the optional fields (None in TrainConfig).
    relative, no_relative = options.pop("relative_features"), options.pop("no_relative")
    if relative and no_relative:
        raise click.UsageError("give --relative or --no-relative, not both")
    overrides = {}
    if options.get("short_mask_ratios") == ():
        options.pop("short_mask_ratios")
        overrides["short_mask_ratios"] = None
    if relative or no_relative:
        overrides["relative_features"] = tuple(relative)
    for key, value in options.items():
        if value is None:
            continue
        overrides[key] = None if key in ("early_stop_patience", "grad_clip", "num_threads", "max_epoch_snippets") and value == 0 else value

    def show(stats) -> None:
        if quiet:
            return
        mark = " *" if stats.best else ""
        err.print(
            f"epoch {stats.epoch}/{stats.epochs}  train {stats.train_loss:.5f}  val {stats.val_loss:.5f}  "
            f"val(masked) {stats.val_masked_error:.5f}  {stats.snippets_per_s:,.0f} snippets/s{mark}",
            markup=False, highlight=False,
        )

    def warn(text: str) -> None:
        err.print(f"warning: {text}", markup=False, highlight=False)

    artifact = train_from_files(
        train_files, val_files, preset=preset, overrides=overrides, progress=show, warn=warn, spec=log_spec
    )
    check_output(output, MODEL, inputs=inputs, force=force, writing=False)  # what appeared meanwhile
    artifact.save(output)
    s = artifact.summary
    if as_json:
        print_json({
            "output": output,
            "sha256": artifact.sha256(),
            "preset": artifact.preset,
            "config": artifact.config.to_dict(),
            "summary": s,
            "history": artifact.history,
            "log_spec": artifact.log_spec,
        })
        return
    rate = sum(h["snippets_per_s"] for h in artifact.history) / max(1, len(artifact.history))
    out = console()
    out.print(f"wrote {output}", markup=False, highlight=False)
    out.print(
        f"preset {artifact.preset}; {s['epochs_run']} epochs, best val loss {s['best_val_loss']:.5f} "
        f"(epoch {s['best_epoch']}); {s['train_snippets']} train / {s['val_snippets']} val snippets; "
        f"{s['seconds']:.1f} s, {rate:,.0f} snippets/s on {s['device']}",
        markup=False, highlight=False,
    )
    short = s["too_short_train"] + s["too_short_val"]
    if short:
        out.print(f"{short} episode(s) shorter than {artifact.snippet_len} steps gave no snippets",
                  markup=False, highlight=False)

