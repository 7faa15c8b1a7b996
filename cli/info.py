"""``oodd-logs info``: what a log holds."""

from __future__ import annotations

import json

import click

from oodd_logs.cli.logspec import INPUT_FILE, logspec_options
from oodd_logs.cli.output import console, each_file, print_json, print_lines


@click.command()
@click.argument("files", nargs=-1, required=True, type=INPUT_FILE)
@logspec_options
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout instead of tables.")
def info(files: tuple[str, ...], as_json: bool, log_spec: dict | None = None) -> None:
    """Describe logs (environment, spaces, episodes, steps, times, labels, damage) and models.

    Logs another tool recorded (MCAP, ROS 1 .bag, ROS 2 bags) are described as the log spec reads
    them (--state ... or --spec FILE). A model (MODEL.pt) is described by its preset, training,
    log spec, masks, detectors and alarm budget; a scan's sidecar is read by `oodd-logs annotations`.
    """
    results, failed = each_file(files, lambda f: _describe(f, log_spec))
    if as_json:
        print_json({"files": results, "failed": failed})
    else:
        for r in results:
            if r.get("kind") == "model":
                _model_table(r)
            else:
                _table(r)
                print_lines("warning", r["warnings"])
    if failed:
        raise SystemExit(1)


def _describe(path: str, log_spec: dict | None) -> dict:
    """A model's or a log's description; a sidecar is refused with the command that reads it."""
    import os

    from oodd_logs.errors import LogFormatError
    from oodd_logs.io.fileio import identify_file
    from oodd_logs.io.loginfo import describe_log

    found = identify_file(path) if os.path.isfile(path) else None
    if found is not None and found.kind in ("model", "torch"):
        from oodd_logs.model.modelinfo import describe_model

        return describe_model(path)
    if found is not None and found.kind == "sidecar":
        raise LogFormatError(f"{path}: is {found.describe()}, a scan's annotations; list them with "
                             f"`oodd-logs annotations {path}`")
    return describe_log(path, log_spec)


def _table(r: dict) -> None:
    from rich.table import Table

    t = Table(title=r["file"], show_header=False, title_justify="left")
    t.add_column("field", style="bold")
    t.add_column("value", overflow="fold")  # field lists and names wrap in a narrow terminal, never cut
    sp = r["steps_per_episode"]
    t.add_row("environment", r["env_id"])
    t.add_row("observation space", _space(r["observation_space"]))
    if r.get("fields"):
        t.add_row("state fields", ", ".join(r["fields"]["state"]))
        t.add_row("action fields", ", ".join(r["fields"]["action"]) or "none")
    elif r.get("names"):
        t.add_row("observation names", ", ".join(r["names"]["observation"]))
        t.add_row("action names", ", ".join(r["names"]["action"]) or "none")
    t.add_row("action space", _space(r["action_space"]) if r["action_space"] else "none")
    t.add_row("time step", f"{r['dt_ns'] / 1e6:g} ms")
    t.add_row("episodes", f"{r['episodes']}" + (f" ({r['segments']} runs)" if r["segments"] != r["episodes"] else ""))
    t.add_row("steps", f"{r['steps']} (per episode min {sp['min']} / median {sp['median']:g} / max {sp['max']})")
    t.add_row("duration", f"{r['duration_s']:.2f} s")
    pert = f"{r['perturbed_episodes']} of {r['episodes']} episodes"
    if r["onset_range"]:
        pert += f", onset steps {r['onset_range'][0]}-{r['onset_range'][1]}"
    t.add_row("perturbed", pert)
    rec = r["recorder"]
    settings = {k: rec[k] for k in ("scenario", "noise_std", "stochasticity", "perturbation", "seed") if rec.get(k)}
    if settings:
        t.add_row("recorder", json.dumps(settings))
    t.add_row("damaged", r["damage"] or "no")
    console().print(t)


def _space(d: dict) -> str:
    if d["type"] == "box":
        return f"Box{tuple(d['shape'])} {d['dtype']}"
    if d["type"] == "discrete":
        return f"Discrete({d['n']})"
    return f"MultiDiscrete({d['nvec']})"


def _strides(pairs: list) -> str:
    """The per-stride thresholds of a CUSUM rule, for a few common strides."""
    shown = [f"{int(k)}: {float(v):.3g}" for k, v in pairs if int(k) in (2, 4, 8)]
    return f"; h at stride {', '.join(shown)}" if shown else ""


def _excursions(n: int | None) -> str:
    """How many nominal excursions the expected rate was extrapolated from, where the rule kept it."""
    return "" if n is None else f" from {n} nominal excursions"


def _tail(rule: dict) -> str:
    """The tail's shape where heavier than exponential, where the calibration data's own alarms
    raised ``h`` above the tail model's, and where the confidence bound raised it further."""
    t, shape = rule.get("tail_h"), rule.get("tail_shape")
    point = rule["h"] if rule.get("point_h") is None else float(rule["point_h"])
    heavy = f" (tail shape ξ={float(shape):.2g})" if shape else ""
    floor = (f" (h raised from the tail model's {float(t):.3g} to hold the calibration data to the budget)"
             if t is not None and point > t else "")
    bound = (f" (h raised from {point:.3g} to its {float(rule['confidence']):.0%} bootstrap bound)"
             if rule["h"] > point and rule.get("confidence") else "")
    return heavy + floor + bound


def _baseline(b: dict | None) -> str:
    """The region baseline of a CUSUM rule, if it has one."""
    if not b:
        return ""
    spread = " and spread" if b.get("spread") else ""
    return (f"; judged against the state region's nominal level{spread} (held-out R² {_num(b['r2'], '.2f')}, "
            f"{b['windows']} nominal windows)")


def _num(x, fmt: str = ".4g") -> str:
    return "-" if x is None else (x if isinstance(x, str) else format(x, fmt))


def _model_table(r: dict) -> None:
    """A model: what it was trained on and how, its log spec, and after fit its detectors and alarm rule."""
    from rich.table import Table

    out = console()
    t = Table(title=r["file"] + "  (an oodd-logs model)", show_header=False, title_justify="left")
    t.add_column("field", style="bold")
    t.add_column("value", overflow="fold")
    m, s, d = r["model"], r["training"]["summary"], r["data"]
    cfg = r["config"]
    t.add_row("sha256", r["sha256"])
    t.add_row("preset", r["preset"] or "none")
    t.add_row("model", f"gMLP, {cfg['n_blocks']} blocks, width {cfg['d_model']}, {m['parameters']:,} parameters; "
                       f"snippets of {m['snippet_len']} steps (context {m['context_len']})"
                       f"{'; predicts its error levels' if cfg.get('predicted_noise') else ''}")
    t.add_row("trained on", f"{d['env_id']}: observations {_space(d['observation_space'])}, actions "
                            f"{_space(d['action_space']) if d['action_space'] else 'none'}"
                            f"{' (model inputs)' if cfg.get('use_actions') else ''}; step {d['dt_ns'] / 1e6:g} ms")
    settings = {k: d["recorder"][k] for k in ("scenario", "perturbation", "noise_std", "episodes", "seed") if d["recorder"].get(k)}
    if settings:
        t.add_row("recorder", json.dumps(settings))
    if s:
        ep = r["training"]["epochs"]
        t.add_row("training", f"{s.get('epochs_run')} of {cfg['epochs']} epochs, {s.get('train_snippets')} train / "
                              f"{s.get('val_snippets')} val snippets, {_num(s.get('seconds'), '.1f')} s on {s.get('device')}")
        for label in ("first", "best", "last"):
            e = ep[label]
            if e:
                t.add_row(f"  epoch {e['epoch']} ({label})", f"train loss {_num(e['train_loss'], '.5f')}, val loss "
                                                           f"{_num(e['val_loss'], '.5f')}, val masked {_num(e['val_masked_error'], '.5f')}")
    spec = r["log_spec"]
    t.add_row("log spec", "none (oodd-logs episode logs)" if not spec else
              "; ".join(f"{k} {', '.join(v) if isinstance(v, list) else v}" for k, v in spec.items() if v not in (None, [])))
    inf = r["inference"]
    if inf is None:
        t.add_row("detectors", "not fitted yet (run `oodd-logs fit`)")
    else:
        fc = inf["fit_config"] or {}
        t.add_row("detectors", f"{inf['num_masks']} masks; methods {', '.join(inf['methods'])} "
                               f"(default {inf['default_method']}); fitted on {inf['num_val_snippets']} validation snippets")
        shares = ", ".join(f"{k} {v:.1%}" for k, v in inf["val_flag_share"].items())
        if shares:
            t.add_row("validation flagged", shares)
        if inf["calibration"]:
            t.add_row("calibration", f"false-alarm rate {_num(inf['calibration']['target'])} -> per-detector rate "
                                     f"{_num(inf['calibration']['rate'])}")
        al = inf["alarms"]
        if al:
            for meth, rule in al["cusum"].items():
                t.add_row(f"alarm rule ({meth})", f"CUSUM k={_num(rule['k'], '.3g')}, h={_num(rule['h'], '.3g')}; "
                                                  f"budget {_num(rule['alarms_per_hour'], 'g')}/h, expected "
                                                  f"{_num(rule['expected_per_hour'], '.2g')}/h"
                                                  + _excursions(rule.get("calibration_excursions"))
                                                  + f", {rule['calibration_alarms']} on the calibration data"
                                                  + _tail(rule)
                                                  + _strides(rule.get("h_by_stride") or [])
                                                  + _baseline(rule.get("baseline")))
            t.add_row("alarm calibration", f"{al['calibration_source']}: {al['calibration_episodes']} episode(s), "
                                           f"{_num(al['calibration_hours'], '.3g')} h; default rule {al['rule']}")
        else:
            t.add_row("alarm rule", f"{inf['default_rule']} (no CUSUM rule fitted)")
        if fc:
            keys = ("detection_err_rate", "false_alarm_rate", "pwr", "alarms_per_hour", "stride", "seed")
            t.add_row("fit settings", ", ".join(f"{k} {fc[k]}" for k in keys if fc.get(k) is not None))
    out.print(t)
    if inf is not None:
        method = inf["default_method"]
        mt = Table(title=f"inference masks and {method} detectors (c context, . visible, # masked)", title_justify="left")
        for col, justify in (("#", "right"), ("mask", "left"), ("N", "right"), ("eps", "right"), ("eps_adj", "right"),
                             ("OOD intervals", "left"), ("val flagged", "right")):
            mt.add_column(col, justify=justify)
        for i, row in enumerate(inf["masks"]):
            iv = " ".join(f"[{_num(lo)}, {'+inf' if hi == 'inf' else _num(hi)})" for lo, hi in row["intervals"][method])
            share = row.get("val_flag_share", {}).get(method)
            mt.add_row(str(i), row["mask"], str(row["visible"]), _num(row.get("eps")), _num(row.get("eps_adj")), iv,
                       "-" if share is None else f"{share:.1%}")
        out.print(mt)
