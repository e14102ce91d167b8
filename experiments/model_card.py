"""Write labkit/recon/models/MODEL_CARD.md from the training records and the evaluation results.

    python experiments/model_card.py --runs runs/train_C runs/train_E --eval experiments/results/eval_models.json \
        --dataset runs/ds_v2 --dataset-commit COMMIT
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import torch

ROOT = Path(__file__).parent.parent
MODELS = ROOT / "labkit" / "recon" / "models"


def _turn_refit(variant: str, run_sha: str, dname: str) -> list[str]:
    """Card lines for a bundled model whose turn classifier was refitted (`labkit train-turn`)."""
    bundled = MODELS / f"pifu_small_{variant}.pt"
    if not bundled.exists():
        return []
    tt = torch.load(bundled, map_location="cpu", weights_only=True).get("turn_training")
    if not tt:
        return []
    if tt["base_model_sha256"] != run_sha:
        raise SystemExit(f"{bundled}: its turn classifier was refitted on model {tt['base_model_sha256'][:12]}, "
                         f"not on this run's {run_sha[:12]}")
    from labkit.recon.train import file_sha256

    return [f"- turn classifier refitted alone, the occupancy network above frozen (`labkit.recon.turn`): over "
            f"{', '.join(tt['channel_names'])}, {tt['labelled_train_views']} labelled training views, {tt['epochs']} "
            f"epochs (best {tt['best_epoch']}), {tt['seconds'] / 60:.1f} min; validation turn accuracy "
            f"{tt['val_accuracy']:.3f} (the picked epoch's)"
            + (f", {tt['val_accuracy_glare_blanked']:.3f} with the glare points blanked"
               if tt.get("val_accuracy_glare_blanked") is not None
               and {"red", "green"} & set(tt["channel_names"]) else ""),
            f"- bundled file sha256: `{file_sha256(bundled)}`",
            f"- command: `{_relative_runs(tt.get('command'), variant) or 'labkit train-turn ...'}`"]


def _card(run: Path) -> dict:
    return json.loads((run / "model.json").read_text())


def _stages(runs: list[Path]) -> list[str]:
    """Card lines for a model trained in several runs, each `--init` from the one before (the last
    one's own details follow in the card)."""
    if len(runs) < 2:
        return []
    out = [f"- trained in {len(runs)} stages on the same data, each started from the one before:"]
    for k, run in enumerate(runs, 1):
        c = _card(run)
        tc, h = c["train_config"], c["history"][-1]
        out.append(f"  {k}. `runs/{run.name}`: {tc['epochs']} epochs, lr {tc['lr']:g} x0.1 after epochs "
                   f"{tc['milestones']}, {c['training_time_s'] / 60:.1f} min, last epoch val 3D-IoU {h['iou_val']:.4f}; "
                   f"from `{tc.get('init') or 'scratch'}`")
    return out


def _relative_runs(command: str | None, variant: str) -> str | None:
    """The recorded command with this machine's absolute run folder written as ``runs/`` (as the card's
    training commands are), so a reader can type it in a checkout. A refit started from the bundled file
    names the training run's model instead: the caller has checked that its occupancy network is that
    run's (``base_model_sha256``), and the bundled file is the refit's output now."""
    if not command:
        return command
    command = re.sub(r"(?<!\S)/\S*?/runs/", "runs/", command)
    return command.replace(f"labkit/recon/models/pifu_small_{variant}.pt ", f"runs/train_{variant}/model.pt ", 1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", nargs="+", type=Path, required=True)
    ap.add_argument("--eval", type=Path, required=True)
    ap.add_argument("--dataset", type=Path, required=True, help="the dataset folder the models were trained on")
    ap.add_argument("--dataset-commit", default="", help="the labkit commit that rendered it")
    ap.add_argument("--extra", type=Path, help="a markdown file appended to the card (experiments, caveats)")
    ap.add_argument("--cases", help="the cases file the dataset was built with (--cases of labkit synth dataset)")
    ap.add_argument("--ablation", nargs="*", type=Path, help="glare_ablation.py JSON files to quote")
    ap.add_argument("--mirror", nargs="*", type=Path, help="mirror_views.py JSON files to quote")
    args = ap.parse_args()
    ev = json.loads(args.eval.read_text())
    from labkit.synth.dataset import load_manifest

    dcfg = load_manifest(args.dataset)["config"]
    dname = args.dataset.name
    lines = ["# Bundled models: small PIFu, variants C (glare points) and E (shadowgraph only)", "",
             "Files: `pifu_small_C.pt`, `pifu_small_E.pt` (float32 state dicts with their config, view, "
             "preprocessing and training history; load with `labkit.recon.infer.load_model`).", ""]
    stages: dict[str, list[Path]] = {}
    for run in args.runs:  # several runs of one variant: stages, each started from the one before
        v = json.loads((run / "model.json").read_text())["train_config"]["variant"]
        stages.setdefault(v, []).append(run)
    for v, runs in stages.items():
        run = runs[-1]
        card = json.loads((run / "model.json").read_text())
        obj = torch.load(run / "model.pt", map_location="cpu", weights_only=True)
        cfg, tc, pre = obj["config"], card["train_config"], obj["preprocess"]
        h = card["history"][-1]
        first = json.loads((runs[0] / "model.json").read_text())["train_config"]
        first_obj = torch.load(runs[0] / "model.pt", map_location="cpu", weights_only=True) if len(runs) > 1 else obj
        lines += [f"## Variant {v}", "",
                  f"- network: {cfg['stacks']} hourglass stacks x {cfg['hg_channels']} channels (stem {cfg['stem_channels']}, "
                  f"hourglass depth {cfg.get('hg_depth', 2)}), MLP {cfg['mlp']}, {cfg['in_channels']} input channels, "
                  f"feature maps at 1/{cfg.get('feature_stride', 4)} of the input, "
                  f"{sum(t.numel() for t in obj['state_dict'].values()) / 1e6:.2f} M parameters",
                  "- differences from the original PIFu's rules (fields of `PIFuConfig`; the full-size default "
                  "has none): " + (", ".join(d for d in (
                      "GroupNorm groups capped at C/4" if cfg.get("norm_rule", "capped") == "capped" else "",
                      "no `al` feedback convs between stacks" if not cfg.get("feedback_convs", False) else "",
                      f"depth fed x{cfg.get('depth_scale', 1.0):g} (PIFu x1.28)" if cfg.get("depth_scale", 1.0) != 1.28 else "",
                      "no out-of-image rule" if not cfg.get("outside_zero", False) else "") if d) or "none"),
                  f"- view: {obj['view']['fov_mm']} mm square, bottom {obj['view']['z_bottom_mm']} mm below the substrate, "
                  f"{obj['view']['size_px']} px",
                  f"- training: {tc['epochs']} epochs, RMSprop lr {tc['lr']} x0.1 after epochs {tc['milestones']}, batch "
                  f"{tc['batch']}, {tc['points_per_sample']} points per image, every {tc['rotation_stride']}. view "
                  f"(rotation stride), seed {tc['seed']}",
                  *([f"- input: {'the silhouette alone (the mask; no glare point of any kind, as the paper' + chr(39) + 's E)' if pre['e_input'] == 'silhouette' else 'the masked backlight and the mask'} "
                     f"(`--e-input {pre['e_input']}`)"] if "e_input" in pre else []),
                  *([f"- initialised from `{first['init']}` (sha256 `{first_obj.get('init_sha256') or '?'}`): the "
                     "weights of the model bundled before, fine-tuned on this dataset (`labkit train --init`); its "
                     "own training is in the git history of this card"] if first.get("init") else []),
                  *_stages(runs),
                  f"- training time: {sum(_card(r)['training_time_s'] for r in runs) / 60:.1f} min on {card['device']} "
                  "(2 shared cores, 1 torch thread, other jobs alongside)",
                  f"- last epoch: loss {h['loss']:.4f}, 3D-IoU train {h['iou_train']:.4f}, val {h['iou_val']:.4f} "
                  "(32^3 grid, 48 samples" + ("; with the turn classifier of the training run, not the refitted one "
                                             "of the bundled file" if tc.get("init") and obj.get("turn_training") is None
                                             else "") + ")",
                  *([f"- glare channels: each glare point grown by a disk of {pre['glare_dilate_px']} px and scaled "
                     f"x{pre['glare_gain']:g} (`preprocess.network_input`; stored in the model, applied to real frames "
                     "alike)"] if "glare_gain" in pre else []),
                  f"- sha256: `{card['sha256']}`",
                  f"- command: `labkit train runs/{dname} --variant {v} --out runs/{run.name} --threads 1 "
                  f"--epochs {tc['epochs']} --milestones {','.join(str(m) for m in tc['milestones'])} "
                  + (f"--lr {tc['lr']:g} " if tc.get("lr", 1e-3) != 1e-3 else "")
                  + (f"--init {tc['init']} " if tc.get("init") else "")
                  + f"--points {tc['points_per_sample']} --rotation-stride {tc['rotation_stride']}"
                  + f" --feature-stride {tc.get('feature_stride', 4)}"
                  + (f" --hg-depth {tc['hg_depth']}" if tc.get("hg_depth", 2) != 2 else "")
                  + (f" --glare-gain {tc['glare_gain']:g} --glare-dilate {tc['glare_dilate_px']}" if "glare_gain" in pre else "")
                  + (f" --e-input {pre['e_input']}" if "e_input" in pre else "")
                  + (" --turn-views" if tc.get("turn_views") else "")
                  + (" --canonical-turn" if tc.get("canonical_turn") else "")
                  + (f" --max-minutes {tc['max_minutes']:g}" if tc.get("max_minutes") else "") + "`",
                  *_turn_refit(v, card["sha256"], dname), ""]
    cases = ", ".join(f"{c['case']} {c['U0_m_s']} m/s"
                      + (f" aspect {c['aspect_eq']:g}/{c.get('aspect_spread', float('nan')):g}" if "aspect_eq" in c else "")
                      for c in dcfg["cases"])
    from labkit.synth.augment import PRESETS, Augment

    aug = Augment.from_dict(dcfg.get("augment") or {})
    preset = next((k for k, a in PRESETS.items() if a == aug), None)
    aug_opt = "" if preset == "none" else f" --augment {preset}" if preset else " --augment AUGMENT.yaml"
    from labkit.synth.dataset import DatasetConfig

    if dcfg["rotations"] != DatasetConfig().rotations:
        aug_opt += f" --rotations {dcfg['rotations']}"
    build = (f"labkit synth dataset runs/{dname} --cases {args.cases}{aug_opt}" if args.cases
             else f"labkit synth dataset runs/{dname}{aug_opt}" + ("   # the defaults" if not aug_opt else ""))
    lines += ["## Data", "", f"    {build}", "",
              f"{len(dcfg['cases'])} sequences ({cases}), {dcfg['time_steps']} time steps from "
              f"{dcfg['t_min_s'] * 1e3:g} to {dcfg['t_max_s'] * 1e3:g} ms, {dcfg['rotations']} views on the grooved "
              f"substrates ({dcfg['rotations_axisymmetric']} on flat), {dcfg['size_px']} px, {dcfg['points']} occupancy "
              f"samples per view (near-surface noise {dcfg['sigmas']} of the half-width), seed {dcfg['seed']}; split "
              f"by time step (k % {dcfg['val_every']} == 3: test, == 7: val)."
              + (f" Rendered at commit {args.dataset_commit}." if args.dataset_commit else "")
              + ("" if preset == "none" else " Augmented per image (`labkit.synth.augment`): " + ", ".join(
                  f"{k} {v}" for k, v in aug.to_dict().items() if v != getattr(Augment(), k)
                  and not (isinstance(v, list) and tuple(v) == getattr(Augment(), k)))
                 + "; each size-augmented shard holds its drop scaled into the reference view (`view_scale`)."),
              "", "## Accuracy (experiments/eval_models.py)", ""]
    c, e = ev["test_C"], ev["test_E"]
    lines += [f"Held-out test split (time steps never seen in training, every view), 3D-IoU at {ev['resolution']}^3 "
              "against the exact shape:", "", "| case | C | E |", "|---|---|---|"]
    for k in c["per_case"]:
        lines.append(f"| {k} | {c['per_case'][k]['mean']:.4f} | {e['per_case'].get(k, {}).get('mean', float('nan')):.4f} |")
    lines += [f"| **all ({c['n']} images)** | **{c['mean']:.4f}** | **{e['mean']:.4f}** |", "",
              f"(1 - IoU) of C is {100 * ev['one_minus_iou_reduction_C_vs_E']:.1f} % below E's (the paper: 18.6 %). "
              "3D-IoU is counted at voxel centres (every 2nd voxel of the grid).", ""]
    if c.get("per_orientation"):
        lines += ["The same test images of the grooved substrates per observation angle (angle between grooves and "
                  "camera axis, binned to the nearest of 0/45/90 deg):", "",
                  "| substrate | alpha | C | E | (1 - IoU) of C below E's |", "|---|---|---|---|---|"]
        for k in sorted(c["per_orientation"], key=lambda k: (k.rsplit(" ", 1)[0], int(k.rsplit(" ", 1)[1]))):
            ci, ei = c["per_orientation"][k]["mean"], e["per_orientation"][k]["mean"]
            sub, a = k.rsplit(" ", 1)
            lines.append(f"| {sub} | {a} | {ci:.4f} | {ei:.4f} | {100 * (1 - (1 - ci) / (1 - ei)) + 0.0:.1f} % |")
        lines.append("")
    if ev.get("sequences"):
        lines += ["Simulated impact sequences (simulated camera -> export -> calibration -> crop -> reconstruction), "
                  "110 frames at 7500 fps, U0 0.7 m/s; delta_V and sigma_V against V_GT from the falling drop:", "",
                  "| substrate | alpha | C: delta_V | C: sigma_V | C: 3D-IoU | E: delta_V | E: sigma_V | E: 3D-IoU |",
                  "|---|---|---|---|---|---|---|---|"]
        seq = ev["sequences"]
        def label(x):
            return x["case"] + (f" aspect {x['aspect_eq']:g}" if "aspect_eq" in x else "")

        for case, alpha in sorted({(label(r), r["alpha_deg"]) for r in seq}):
            r = {x["variant"]: x for x in seq if label(x) == case and x["alpha_deg"] == alpha}
            cells = []
            for v in ("C", "E"):
                x = r.get(v)
                cells += [f"{100 * x['delta_V']:.2f} %", f"{100 * x['sigma_V']:.2f} %", f"{x['mean_iou']:.4f}"] if x else ["", "", ""]
            lines.append(f"| {case} | {alpha:g} | " + " | ".join(cells) + " |")
        lines.append("")
    for path in args.ablation or []:
        ab = json.loads(path.read_text())
        rows = {r["input"]: r["mean"] for r in ab["models"] if r["variant"] == "C" and r["sha256"] == ev["models"]["C"]["sha256"][:12]}
        if "without glare points" in rows:
            gap = rows["as trained"] - rows["without glare points"]
            verdict = (f"Blanking the lateral glare points costs it {gap:.4f}" if gap >= 0.002 else
                       "The lateral glare points alone barely matter to it")
            text = (f"Glare-point ablation (`experiments/glare_ablation.py`, {ab['n']} {ab['split']} images of "
                    f"{Path(ab['dataset']).name}, 64^3 truth): C {rows['as trained']:.4f} with its glare points, "
                    f"{rows['without glare points']:.4f} with the lateral LEDs' (red, green) blanked")
            if "silhouette only" in rows:
                all_gap = rows["as trained"] - rows["silhouette only"]
                text += (f", {rows['silhouette only']:.4f} with every glare point blanked, the backlight's p=1 point "
                         f"included (blue zeroed too: the silhouette alone, what the paper's E sees). {verdict}; "
                         f"blanking them all costs {all_gap:.4f}.")
            else:
                text += f". {verdict}."
            lines += [text, ""]
    for path in args.mirror or []:
        mv = json.loads(path.read_text())
        rows = [r for r in mv["models"] if r["sha256"] in (ev["models"]["C"]["sha256"][:12], ev["models"]["E"]["sha256"][:12])]
        if rows:
            lines += [f"Mirror views (`experiments/mirror_views.py`, {mv['pairs']} pairs of {mv['split']} views at +-phi, "
                      f"phi = {mv['angles_deg']} deg, of {Path(mv['dataset']).name}: the same silhouette, 3D-IoU "
                      f"{mv['gt_pair_iou']:.3f} between the two drops). A model that tells the two apart scores higher "
                      "against its own view's truth than against the mirror view's:", "",
                      ]
            sym = all("symmetry" in r for r in rows)
            lines += ["| model | input | own | mirror | discrimination |" + (" front-back symmetry |" if sym else ""),
                      "|---|---|---|---|---|" + ("---|" if sym else "")]
            lines += [f"| {r['variant']} | {r['input']} | {r['own']:.4f} | {r['mirror']:.4f} | {r['discrimination']:+.4f} |"
                      + (f" {r['symmetry']:.4f} |" if sym else "") for r in rows]
            if sym:
                lines += ["", "(front-back symmetry: 3D-IoU of a prediction with its mirror image in depth; the true "
                          f"drops: {mv['gt_pair_iou']:.3f}.)"]
            if mv.get("turn_probe_accuracy"):
                lines += ["", "A small CNN trained to tell which way the drop is turned from one input reaches on the "
                          "test views: " + ", ".join(f"{k} {v:.3f}" for k, v in mv["turn_probe_accuracy"].items())
                          + " (chance 0.5)."]
            lines.append("")
    lines += ["## Limits", "",
              "Trained on labkit's parametric impact shapes and its geometric-optics renderer only: no DNS shapes, no "
              "real photographs. Expect a domain gap on real frames (the paper's synthetic-to-real caveats apply). "
              "The reconstruction scales the model's view to the drop (D0 x 4.8 mm / 2.1 mm); drops of fewer than "
              "28 px across (`labkit.recon.pipeline.MIN_DROP_PX`) are flagged, not reconstructed."]
    if args.extra:
        lines += ["", args.extra.read_text().strip()]
    (MODELS / "MODEL_CARD.md").write_text("\n".join(lines) + "\n")
    print((MODELS / "MODEL_CARD.md").read_text())


if __name__ == "__main__":
    main()
