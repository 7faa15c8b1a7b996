"""Train one config on a recorded scenario and report reconstruction and separation quality.

The driver behind the preset-sizing tables in docs/model.md. It reads ``DIR/{scen}_train.mcap``,
``{scen}_val.mcap`` and ``{scen}_test_ood.mcap``, trains with a preset plus JSON overrides, and
prints one JSON line: epochs, training seconds, snippets/s, best validation loss, and a
detector-free separability check: AUROC of ID validation snippets against test snippets whose whole
reconstruction window is perturbed, scoring each snippet by its mean masked error over 10 random
masks with 3 visible reconstruction steps. Example::

    WORK=$(mktemp -d)
    oodd-logs record mountaincar -o $WORK/mc_train.mcap --episodes 200 --seed 1 --noise 0.005
    oodd-logs record mountaincar -o $WORK/mc_val.mcap --episodes 50 --seed 2 --noise 0.005
    oodd-logs record mountaincar -o $WORK/mc_test_ood.mcap --episodes 20 --seed 3 --noise 0.005 --perturb force=0.5
    python -m benchmarks.experiments.model_quality $WORK mc cpu-classic '{"epochs": 20}'

``--smoke`` records three short CartPole logs into a temporary folder and trains the ``tiny``
preset for one epoch; ``--out`` also writes the JSON line to a file.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np
import torch

from benchmarks.common import emit
from oodd_logs.io.reader import read_log
from oodd_logs.model.dynamics import snippet_errors
from oodd_logs.model.snippets import build_snippets
from oodd_logs.train.loop import train_model
from oodd_logs.train.presets import get_preset


def _smoke_logs(folder: str) -> None:
    """Short seeded CartPole logs named as the script reads them (scenario name ``cp``)."""
    from oodd_logs.recorders.scenarios import record_scenario

    for part, seed, n, perturb in (("train", 1, 4, None), ("val", 2, 2, None), ("test_ood", 3, 2, "length=0.2")):
        record_scenario("cartpole", os.path.join(folder, f"cp_{part}.mcap"), episodes=n, seed=seed, noise=0.001,
                        max_steps=80, perturb=perturb, onset=(10, 20) if perturb else None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", nargs="?", help="holds SCEN_train.mcap, SCEN_val.mcap, SCEN_test_ood.mcap")
    ap.add_argument("scen", nargs="?", help="the logs' name prefix")
    ap.add_argument("preset", nargs="?", help="training preset")
    ap.add_argument("overrides", nargs="?", default="{}", help="TrainConfig fields over the preset, as JSON")
    ap.add_argument("--out", help="write the JSON line to this file too")
    ap.add_argument("--smoke", action="store_true", help="tiny logs and the tiny preset for one epoch")
    args = ap.parse_args()
    if args.smoke:
        args.folder = args.folder or tempfile.mkdtemp(prefix="model_quality_")
        _smoke_logs(args.folder)
        args.scen, args.preset, args.overrides = "cp", "tiny", '{"epochs": 1}'
    if not (args.folder and args.scen and args.preset):
        ap.error("give FOLDER SCEN PRESET (or --smoke)")
    folder, scen, preset = args.folder, args.scen, args.preset
    over = json.loads(args.overrides)
    over.setdefault("num_threads", 1)
    tr, va, te = (read_log(os.path.join(folder, f"{scen}_{part}.mcap")) for part in ("train", "val", "test_ood"))
    cfg = get_preset(preset).train_config(**{k: (tuple(v) if k == "mask_ratios" else v) for k, v in over.items()})
    t0 = time.time()
    art = train_model(tr.episodes, va.episodes, tr.header, cfg)
    secs = time.time() - t0
    torch.set_num_threads(1)
    C, R = cfg.context_len, cfg.recon_len
    rng = np.random.default_rng(123)
    masks = np.zeros((10, C + R), bool)
    masks[:, C:] = True
    for i in range(10):
        masks[i, C + rng.choice(R, 3, replace=False)] = False  # 3 visible reconstruction steps
    ev = build_snippets(va.episodes, art.encoder, C + R, 2)
    e_id = snippet_errors(art.model, ev.snippets, masks).mean(1)
    ts = build_snippets(te.episodes, art.encoder, C + R, 2)
    ood = np.array([te.episodes[e].observation_perturbed[s + C : s + C + R].all() for e, s in zip(ts.episode, ts.start, strict=True)])
    e_ood = snippet_errors(art.model, ts.snippets[ood], masks).mean(1)
    ranks = np.concatenate([e_id, e_ood]).argsort().argsort()
    auroc = (ranks[len(e_id) :].sum() - len(e_ood) * (len(e_ood) - 1) / 2) / (len(e_id) * len(e_ood))
    h = art.history
    emit(json.dumps({
        "scen": scen, "preset": preset, "over": over, "epochs": len(h), "train_s": round(secs, 1),
        "sps": round(float(np.mean([x["snippets_per_s"] for x in h]))), "best_val": round(art.summary["best_val_loss"], 5),
        "best_epoch": art.summary["best_epoch"], "id_err_N3": round(float(e_id.mean()), 5),
        "ood_err_N3": round(float(e_ood.mean()), 5), "auroc_N3": round(float(auroc), 4),
        "params": art.summary["parameters"], "curve": [round(x["val_loss"], 4) for x in h],
    }), args.out)


if __name__ == "__main__":
    main()
