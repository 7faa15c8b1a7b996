"""Train one config on a recorded scenario and report reconstruction and separation quality.

The driver behind the preset-sizing tables in docs/model.md. It reads ``DIR/{scen}_train.mcap``,
``{scen}_val.mcap`` and ``{scen}_test_ood.mcap``, trains with a preset plus JSON overrides, and
prints one JSON line: epochs, training seconds, snippets/s, best validation loss, and a
detector-free separability check: AUROC of ID validation snippets against test snippets whose whole
reconstruction window is perturbed, scoring each snippet by its mean masked error over 10 random
masks with 3 visible reconstruction steps. Example::

    oodd-logs record mountaincar -o /tmp/q/mc_train.mcap --episodes 200 --seed 1 --noise 0.005
    oodd-logs record mountaincar -o /tmp/q/mc_val.mcap --episodes 50 --seed 2 --noise 0.005
    oodd-logs record mountaincar -o /tmp/q/mc_test_ood.mcap --episodes 20 --seed 3 --noise 0.005 --perturb force=0.5
    python benchmarks/model_quality.py /tmp/q mc cpu-classic '{"epochs": 20}'
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np
import torch

from oodd_logs.dynamics import snippet_errors
from oodd_logs.presets import get_preset
from oodd_logs.reader import read_log
from oodd_logs.snippets import build_snippets
from oodd_logs.train import train_model


def main() -> None:
    folder, scen, preset = sys.argv[1:4]
    over = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}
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
    print(json.dumps({
        "scen": scen, "preset": preset, "over": over, "epochs": len(h), "train_s": round(secs, 1),
        "sps": round(float(np.mean([x["snippets_per_s"] for x in h]))), "best_val": round(art.summary["best_val_loss"], 5),
        "best_epoch": art.summary["best_epoch"], "id_err_N3": round(float(e_id.mean()), 5),
        "ood_err_N3": round(float(e_ood.mean()), 5), "auroc_N3": round(float(auroc), 4),
        "params": art.summary["parameters"], "curve": [round(x["val_loss"], 4) for x in h],
    }), flush=True)


if __name__ == "__main__":
    main()
