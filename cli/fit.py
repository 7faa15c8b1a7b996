"""``oodd-logs fit``: choose inference masks and fit their detectors on validation logs."""

from __future__ import annotations

import click

from oodd_logs.cli.logspec import INPUT_FILE, logspec_options
from oodd_logs.cli.output import console, err_console, print_json

_METHODS = ["intervals", "mean_std", "max"]


@click.command()
@click.argument("model", type=INPUT_FILE)
@click.argument("val_files", nargs=-1, required=True, type=INPUT_FILE)
@click.option("-o", "--output", type=click.Path(dir_okay=False),
              help="Fitted artifact to write (default: MODEL with suffix .fitted.pt; MODEL itself only if named here).")
@click.option("--threshold", type=click.Choice(_METHODS), help="Default threshold method for scan.  [default: intervals]")
@click.option("--num-inf-masks", type=click.IntRange(min=1), help="M: inference masks (one detector each).")
@click.option("--min-unmasked", type=click.IntRange(min=0), help="Fewest visible reconstruction steps of a candidate.")
@click.option("--max-unmasked", type=click.IntRange(min=0), help="Most visible reconstruction steps of a candidate.")
@click.option("--visible-counts", metavar="N,N,...",
              help="Draw candidates for exactly these visible counts, each keeping its share of the masks "
                   "(instead of the min-max range), e.g. 3,22,26.")
@click.option("--masks", metavar="MASK,MASK,...",
              help="Use exactly these inference masks instead of choosing them, written as info shows them "
                   "(c context, . visible, # masked), e.g. prediction masks that hide only the last steps.")
@click.option("--whiten", is_flag=True, default=None,
              help="Judge each mask's residuals by their Mahalanobis norm under the validation windows' covariance "
                   "(with --masks that hide a long stretch; continuous states only).")
@click.option("--forecast-detector", is_flag=True, default=None,
              help="Add a detector whose mask hides every step after the context, judged by its whitened "
                   "residuals (continuous states only).")
@click.option("--num-per-unmasked", type=click.IntRange(min=1), help="Candidate masks drawn per visible count.")
@click.option("--pwr", type=click.FloatRange(min=0), help="β in eps_adj = N^β · eps (0 = no adjustment).")
@click.option("--detection-err-rate", type=click.FloatRange(min=0, max=1, min_open=True, max_open=True),
              help="Share of validation errors taken as low-density, per detector.")
@click.option("--false-alarm-rate", type=click.FloatRange(min=0, max=1, min_open=True, max_open=True),
              help="Calibrate the per-detector rate so that all detectors together flag at most this share of "
                   "held-out validation snippets (overrides --detection-err-rate).")
@click.option("--alarms-per-hour", type=click.FloatRange(min=0, min_open=True),
              help="False-alarm budget of the CUSUM alarm rule, per hour of nominal operation at the logs' step "
                   "rate.  [default: 1]")
@click.option("--calibrate", "calibrate_files", multiple=True, type=INPUT_FILE,
              help="Nominal log that fits the alarm budget only (repeat for several). Default: the last "
                   "quarter of the validation episodes is held out for it (--calibration-share).")
@click.option("--calibration-share", type=click.FloatRange(min=0, max=1, max_open=True),
              help="Share of validation episodes held out to fit the alarm budget when no --calibrate log "
                   "is given (0: calibrate on the fitting episodes).  [default: 0.25]")
@click.option("--alarm-rule", type=click.Choice(["cusum", "any-detector"]),
              help="Default alarm rule for scan.  [default: cusum]")
@click.option("--alarm-design-score", type=click.FloatRange(min=1, min_open=True),
              help="Combined score (error / threshold) of the change the CUSUM rule catches fastest.  [default: 4]")
@click.option("--alarm-confidence", type=click.FloatRange(min=0, max=1, max_open=True),
              help="Confidence that the CUSUM rule's false alarms stay within the budget (its threshold's "
                   "bootstrap quantile over the calibration episodes; 0: the point estimate).  [default: 0.9]")
@click.option("--region-baseline/--no-region-baseline", default=None,
              help="Let the CUSUM rule judge each snippet against nominal snippets of the same state region, "
                   "where that explains the calibration scores.  [default: on]")
@click.option("--min-error-dist", type=click.FloatRange(min=0), help="Narrowest finite OOD interval kept.")
@click.option("--min-error-dist-mode", type=click.Choice(["relative", "absolute"]),
              help="relative: fraction of the errors' central 90% range; absolute: error units.  [default: relative]")
@click.option("--mean-std-k", type=float, help="k of the mu + k·sigma threshold.  [default: 3]")
@click.option("--max-c", type=click.FloatRange(min=0, min_open=True), help="c of the c·max threshold.  [default: 1]")
@click.option("--seed", type=int, help="Seed of the candidate masks.  [default: 0]")
@click.option("--stride", type=click.IntRange(min=1), help="Steps between validation snippet starts (default: the model's val_stride).")
@click.option("--batch-size", type=click.IntRange(min=1), help="(snippet, mask) pairs per forward pass.  [default: 2048]")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), help="Where to run (auto: cuda if available).")
@click.option("--num-threads", type=click.IntRange(min=0), help="torch CPU threads (0 = torch's default, the default).")
@click.option("--precision", type=click.Choice(["fp32", "bf16"]),
              help="Number format the errors are computed and fitted in; scans use it by default. bf16 needs "
                   "bf16 units (AMX or AVX-512-bf16 CPUs, CUDA).  [default: fp32]")
@logspec_options
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout instead of tables.")
@click.option("--force", is_flag=True,
              help="Write the output over an existing file that is not a model artifact (never over a validation log).")
def fit(model, val_files, output, as_json, force, calibrate_files, log_spec=None, **options) -> None:
    """Fit inference masks and detectors of MODEL on VAL_FILES (logs of normal episodes).

    Unset options come from the preset MODEL was trained with. Writes a new artifact; MODEL is
    left untouched unless `-o MODEL` is given. Logs another tool recorded are read with the log
    spec stored in MODEL; the spec options override its keys for this run.
    """
    from oodd_logs.detect.fitting import default_output_path
    from oodd_logs.detector import Detector
    from oodd_logs.io.fileio import MODEL, check_output

    err = err_console()
    out_path = output if output is not None else default_output_path(model)
    # -o MODEL rewrites the model in place (documented); a validation log is never written over
    check_output(out_path, MODEL, inputs=[model, *val_files, *calibrate_files], replaces=[model] if output else (),
                 force=force)
    overrides = {k: v for k, v in options.items() if v is not None}
    if "visible_counts" in overrides:
        try:
            overrides["visible_counts"] = tuple(int(n) for n in overrides["visible_counts"].split(","))
        except ValueError:
            raise click.BadParameter(f"{overrides['visible_counts']!r} is not a comma-separated list of counts",
                                     param_hint="--visible-counts") from None
    if "masks" in overrides:
        overrides["masks"] = tuple(m.strip() for m in overrides["masks"].split(",") if m.strip())
    if overrides.get("num_threads") == 0:
        overrides["num_threads"] = None  # CLI 0 = leave torch's default (None in FitConfig)

    def warn(text: str) -> None:
        err.print(f"warning: {text}", markup=False, highlight=False)

    detector = Detector.load(model).refit(val_files, warn=warn, log_spec=log_spec,
                                          calibrate=list(calibrate_files) or None, **overrides)
    result = detector.fit_result_
    result.output = detector.save(out_path)
    doc = result.to_dict()
    if as_json:
        print_json(doc)
        return
    _print_tables(doc)


def _fmt_intervals(intervals) -> str:
    parts = []
    for lo, hi in intervals:
        a = lo if isinstance(lo, str) else f"{lo:.4g}"
        b = "+inf" if hi == "inf" else f"{hi:.4g}"
        parts.append(f"[{'-inf' if a == '-inf' else a}, {b})")
    return " ".join(parts)


def _print_tables(doc: dict) -> None:
    from rich.table import Table

    out = console()
    method = doc["default_method"]
    out.print(f"wrote {doc['output']}", markup=False, highlight=False)
    cfg = doc["config"]
    out.print(
        f"{doc['num_snippets']} validation snippets from {doc['num_episodes']} episode(s) (stride {cfg['stride']}); "
        f"{doc['num_candidates']} candidate masks, kept {len(doc['masks'])} (pwr {cfg['pwr']}); "
        f"{doc['error_seconds']:.1f} s in the model ({cfg.get('precision', 'fp32')})",
        markup=False, highlight=False,
    )
    if doc["too_short"]:
        out.print(f"{len(doc['too_short'])} validation episode(s) shorter than a snippet gave none",
                  markup=False, highlight=False)
    table = Table(title=f"inference masks and {method} detectors (c context, . visible, # masked)")
    for col, justify in (("#", "right"), ("mask", "left"), ("N", "right"), ("eps", "right"), ("eps_adj", "right"),
                         ("OOD intervals", "left"), ("val flagged", "right")):
        table.add_column(col, justify=justify)
    for m, row in enumerate(doc["masks"]):
        table.add_row(
            str(m), row["mask"], str(row["visible"]), f"{row['eps']:.4g}", f"{row['eps_adj']:.4g}",
            _fmt_intervals(row["intervals"][method]), f"{row['val_flag_share'][method]:.1%}",
        )
    out.print(table)
    shares = doc["val_flag_share"]
    text = ", ".join(f"{meth} {shares[meth]:.1%}" + (" (default)" if meth == method else "") for meth in _METHODS)
    out.print(f"validation snippets flagged by any detector: {text}", markup=False, highlight=False)
    cal = doc.get("calibration")
    if cal:
        row = next(r for r in cal["sweep"] if r["rate"] == cal["rate"])
        out.print(
            f"calibrated for a false-alarm rate of {cal['target']:.1%}: per-detector rate {cal['rate']:g}, "
            f"which flagged {row['combined']:.1%} of held-out validation snippets (first half fits, second judged)",
            markup=False, highlight=False,
        )
    alarms = doc.get("alarms")
    if alarms:
        rule = alarms["cusum"][method]
        hours = alarms["hours"]
        expected = rule["expected_per_hour"]
        n_exc = rule.get("calibration_excursions")
        shape = rule.get("tail_shape")
        heavy = f" (tail shape ξ={shape:.2g}: heavier than exponential)" if shape else ""
        of = f" from the tail of {n_exc} nominal excursions{heavy}" if n_exc is not None else ""
        few = f" ({n_exc})" if n_exc is not None else ""
        how = (f"expected {expected:.2g} false alarm(s) per hour of nominal operation{of}" if expected is not None
               else f"too few nominal excursions{few} to model the tail, so h is half again above the largest seen")
        out.print(
            f"alarm rule ({alarms['rule']} by default): CUSUM on the combined score, k={rule['k']:.3g}, "
            f"h={rule['h']:.3g}; {how} (budget {rule['alarms_per_hour']:g}/h); it raised "
            f"{rule['calibration_alarms']} on the calibration data: {alarms['episodes']} episode(s), "
            f"{hours:.3g} h, {alarms['source']}",
            markup=False, highlight=False,
        )
        point = rule["h"] if rule.get("point_h") is None else rule["point_h"]
        if rule.get("tail_h") is not None and point > rule["tail_h"]:
            from oodd_logs.detect.alarms import calibration_allowance

            allowed = calibration_allowance(rule["alarms_per_hour"], hours)
            out.print(
                f"h raised from the tail model's {rule['tail_h']:.3g} so that the calibration data raise at most "
                f"{allowed} alarm(s), the budget's count over their {hours:.3g} h rounded up",
                markup=False, highlight=False,
            )
        if rule["h"] > point:
            out.print(
                f"h raised from {point:.3g} to the {rule['confidence']:.0%} bound of the thresholds fitted on "
                f"{rule['resamples']} resamples of the calibration episodes: the budget holds with that confidence",
                markup=False, highlight=False,
            )
        base = rule.get("baseline")
        if base is not None:
            out.print(
                f"region baseline: each snippet judged against the nominal snippets of its state region "
                f"(held-out R² {base['r2']:.2f}, weight {base['weight']:.2f}, {base['windows']} nominal windows)"
                + ("; each excess divided by its region's spread" if base.get("spread") else ""),
                markup=False, highlight=False,
            )
        elif rule.get("baseline_r2") is not None:
            out.print(f"region baseline: not used (it explained {max(rule['baseline_r2'], 0.0):.0%} of the held-out "
                      "nominal scores)", markup=False, highlight=False)
        if hours * rule["alarms_per_hour"] < 3:
            out.print(
                f"note: {hours:.3g} h of calibration data cannot show a rate of {rule['alarms_per_hour']:g}/h "
                "directly; the threshold extrapolates the tail of the nominal excursions (give more nominal "
                "operation with --calibrate for a firmer figure)",
                markup=False, highlight=False,
            )
    if method == "intervals":
        out.print(
            f"(each interval detector flags at most {cfg['detection_err_rate']:.1%} of validation snippets; "
            "the combined share grows with the number of masks)",
            markup=False, highlight=False,
        )
