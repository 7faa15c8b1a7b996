"""Grid-world model variants (weight decay, width, depth, training seed) on the experiment's logs.

One variant at one slip p: copies the experiment's logs (``--src``, default the cache
``/tmp/oodd-exp/gridworld/pP`` that ``benchmarks/experiments.py`` fills), trains and fits with
``experiments.train_and_fit`` on ``ENVS["gridworld"]`` with the variant's TrainConfig fields on top,
and evaluates exactly as ``experiments.run_group`` does (ID scan, calibrated detectors, the
perturbed test pooled with the unperturbed one, stride 1, the preset's fit), without PEDM.
Writes ``WORK/VARIANT/pP/result.json``; ``--table`` prints every result found under WORK.

    python benchmarks/gridworld_variants.py b6 0.3 --work /tmp/gw-reg
    python benchmarks/gridworld_variants.py --table --work /tmp/gw-reg

``--reuse`` copies the experiment's trained model instead of training (a reproduction check).
"""
import argparse
import glob
import json
import os
import shutil
import sys
from dataclasses import replace

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import experiments as ex  # noqa: E402
import torch  # noqa: E402
from experiments_spec import ENVS  # noqa: E402

from oodd_logs.artifact import Artifact  # noqa: E402
from oodd_logs.evaluate import rejudge, scan_for_evaluation  # noqa: E402

VARIANTS = {
    "base": {},
    "wd0.05": {"weight_decay": 0.05},
    "wd0.5": {"weight_decay": 0.5},
    "d32": {"d_model": 32, "d_ffn": 128},
    "b6": {"n_blocks": 6},
    "b3": {"n_blocks": 3},
    "b3s1": {"n_blocks": 3, "seed": 1},
    "b3s2": {"n_blocks": 3, "seed": 2},
    "b24": {"n_blocks": 24},
    "s1": {"seed": 1},
    "s2": {"seed": 2},
    "wd0.05s1": {"weight_decay": 0.05, "seed": 1},
    "b6s1": {"n_blocks": 6, "seed": 1},
}


def table(work: str) -> None:
    for f in sorted(glob.glob(os.path.join(work, "*", "p*", "result.json"))):
        d = json.load(open(f))
        m = d["m"]
        print(f"| {d['variant']} | {d['p']} | {d['best_epoch']}/{d['epochs_run']} | {d['best_val']:.3f} | "
              f"{d['train_at_best']:.3f} | " + " / ".join(f"{m[k]['f1']:.3f}" for k in ("intervals", "intervals_cal", "mean_std", "max"))
              + f" | {m['intervals']['id_recall']:.3f} | {m['intervals']['step_auroc']:.3f} | "
              f"{d['last']['train_loss']:.3f}/{d['last']['val_loss']:.3f} |")


ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("variant", nargs="?", choices=sorted(VARIANTS))
ap.add_argument("p", nargs="?", type=float)
ap.add_argument("--work", default="/tmp/gw-reg")
ap.add_argument("--src", default=None, help="the experiment's group folder (default /tmp/oodd-exp/gridworld/pP)")
ap.add_argument("--reuse", action="store_true", help="copy the experiment's model (reproduction check)")
ap.add_argument("--table", action="store_true")
a = ap.parse_args()
if a.table:
    table(a.work)
    sys.exit(0)
if a.variant is None or a.p is None:
    ap.error("give VARIANT and P, or --table")
torch.set_num_threads(1)
src = a.src or f"/tmp/oodd-exp/gridworld/p{a.p:g}"
gdir = os.path.join(a.work, f"{a.variant}{'-reuse' if a.reuse else ''}", f"p{a.p:g}")
os.makedirs(gdir, exist_ok=True)
names = ["train.mcap", "val.mcap", "test-id.mcap", "test-rotation=90.mcap"] + (["model.pt", "model.fitted.pt"] if a.reuse else [])
for n in names:
    if not os.path.exists(os.path.join(gdir, n)):
        shutil.copy2(os.path.join(src, n), os.path.join(gdir, n))
spec = replace(ENVS["gridworld"], train_overrides={**ENVS["gridworld"].train_overrides, **VARIANTS[a.variant]})
args = argparse.Namespace(threads=1, epochs=None, retrain=False, batch_size=512)
fitted, info = ex.train_and_fit(gdir, spec, args)

art = Artifact.load(fitted)
id_scans = scan_for_evaluation([os.path.join(gdir, "test-id.mcap")], art, stride=spec.scan_stride, batch_size=512)
cal, cal_info = ex.calibrated_detectors(art)
id_scans[ex.CALIBRATED] = [rejudge(id_scans["intervals"][0], ex.CALIBRATED, cal)]
res = ex.evaluate_ours(fitted, os.path.join(gdir, "test-rotation=90.mcap"), id_scans, spec, args, cal)
s, h = art.summary, art.history
be = s["best_epoch"]
out = {"variant": a.variant, "p": a.p, "cfg": {k: art.config.to_dict()[k] for k in ("n_blocks", "d_model", "d_ffn", "weight_decay")},
       "params": s.get("parameters"), "epochs_run": s["epochs_run"], "best_epoch": be, "best_val": s["best_val_loss"],
       "train_at_best": h[be - 1]["train_loss"], "last": {k: h[-1][k] for k in ("epoch", "train_loss", "val_loss")},
       "train_s": s.get("seconds"), "cal_rate": cal_info["rate"],
       "m": {m: {"f1": r["ood"]["f1"], "id_recall": r["id"]["recall"], "id_prec": r["id"]["precision"],
                 "step_auroc": r["step_auroc"], "snip_auroc": r["snippet_auroc"]} for m, r in res["ours"].items()},
       "history": [(x["epoch"], round(x["train_loss"], 4), round(x["val_loss"], 4)) for x in h]}
json.dump(out, open(os.path.join(gdir, "result.json"), "w"), indent=1)
print(json.dumps({k: v for k, v in out.items() if k != "history"}, indent=1))
