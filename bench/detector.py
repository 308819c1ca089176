"""2D detectors on a survey: mAP table after a fixed CPU training budget, and inference speed vs raw torchvision.

    .venv/bin/python bench/detector.py [--survey DIR] [--budget-min 30] [--archs a,b,...] [--max-size 640]
        [--weights auto|coco|imagenet|none|PATH] [--device auto|cpu|cuda] [--workers N] [--batch-size N|auto]

--survey defaults to the `small` synthetic survey (generated once into bench/out/synth-small-0).
--budget-min is the total training time, split evenly between the architectures. Each is trained on
the survey's train split (the schedule is planned to fit its share, from a timed calibration step), then
scored on the test split (thesis protocol: 11-point AP, IoU 0.2..0.8, AP50 per class).
--weights picks the starting weights as `reeflift detector train --weights` does (torchvision's files
from the torch hub cache, never downloaded; default auto: coco when cached, else none); pretrained
models get the fine-tuning schedule (half the learning rate, torchvision's trainable stages).

--layout-speed: only seconds per training iteration, from-scratch layout (GroupNorm, all stages train) vs
the fine-tuning layout (FrozenBatchNorm, torchvision's 3 trainable stages), alternately, with random
weights written into a temporary hub cache (speed does not depend on the weights' values).

Inference: reeflift's `predict_images` (JPEG decode, resize, batched forward, thresholds, box mapping) in
images/s, next to the same model in eval mode called on batches of the same images already in memory as
full-resolution tensors (torchvision resizes them itself): overhead = reeflift time / raw time - 1.
Both run in this process, alternately, best of --repeat, so machine load affects both alike.
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # see core/detection/__init__.py

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from core.detection.checkpoint import detector_device, load_detector  # noqa: E402
from core.detection.data import AugmentConfig, DetectionDataset, LabelMap, collate, collect_targets, read_image, to_tensor  # noqa: E402
from core.detection.evaluate import THESIS_2D, THESIS_IOUS, evaluate_survey, write_report  # noqa: E402
from core.detection.models import ModelSpec, build_model  # noqa: E402
from core.detection.predict import predict_images  # noqa: E402
from core.detection.surveyview import load_image_survey, split_image_ids  # noqa: E402
from core.detection.train import TrainConfig, make_optimizer, probe_batch_size, resolve_weights, train_detector  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_ARCHS = "retinanet_r50,fasterrcnn_r50,fasterrcnn_mobilenet_v3,retinanet_r18"


def default_survey() -> Path:
    out = ROOT / "bench" / "out" / "synth-small-0"
    if not (out / "annotations.json").exists():
        from core.synth import generate_survey

        print(f"generating the small synthetic survey into {out} ...", flush=True)
        generate_survey("small", 0, out, progress=False)
    return out


def calibrate(survey, cfg: TrainConfig, device: torch.device, steps: int = 2) -> tuple[float, int]:
    """Seconds per training iteration of this config on this machine (after one warm-up step). The layout
    and frozen stages are those of cfg's weights (a pretrained model trains fewer parameters); the weights
    themselves are random: speed does not depend on them. AMP on CUDA as train_detector.
    Returns (seconds per iteration, batch size): batch None is probed on CUDA as train_detector does."""
    cfg, _ = resolve_weights(cfg, survey.vocabulary)
    targets = collect_targets(survey)
    ids = split_image_ids(survey, cfg.split)
    ds = DetectionDataset(survey, ids, targets, LabelMap(survey.vocabulary), cfg.min_size, cfg.max_size,
                          augment=cfg.augment, seed=cfg.seed)
    spec = ModelSpec(cfg.arch, len(survey.vocabulary), cfg.min_size, cfg.max_size, norm=cfg.norm,
                     extra=dict(cfg.model_extra))
    model = build_model(spec, trainable_backbone_layers=cfg.resolved_trainable_layers()).to(device).train()
    opt = make_optimizer(model, cfg)
    amp = device.type == "cuda" and cfg.amp is not False
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    batch_size = cfg.batch_size
    if batch_size is None:
        batch_size = probe_batch_size(model, ds, cfg.optimizer, device, amp) if device.type == "cuda" else 4
    times = []
    for k in range(steps + 1):
        batch = [ds[(k * batch_size + j) % len(ds)] for j in range(batch_size)]
        images, tgts, _ = collate(batch)
        images = [im.to(device) for im in images]
        tgts = [{kk: v.to(device) for kk, v in t.items()} for t in tgts]
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        with torch.autocast(device_type=device.type, dtype=torch.float16, enabled=amp):
            loss = sum(model(images, tgts).values())
        opt.zero_grad()
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
    return min(times[1:]), batch_size


def speed(detector, survey, ids: list[int], batch_size: int, repeat: int) -> dict:
    """Best-of-`repeat` seconds for reeflift predict_images and raw model(batch) on the same images."""
    infos = [(i, survey.images[i]) for i in ids]
    full = [to_tensor(read_image(info)) for _, info in infos]  # raw gets decoded images for free
    model = detector.model.eval()
    model.transform.min_size = (detector.spec.min_size,)
    # Same post-processing settings for both (predict_images sets them; raw inherits them).
    predict_images(detector, infos[:batch_size], batch_size=batch_size)

    def raw() -> None:
        with torch.inference_mode():
            for s in range(0, len(full), batch_size):
                model(full[s:s + batch_size])

    def ours() -> None:
        predict_images(detector, infos, batch_size=batch_size)

    raw()  # warm-up
    t_raw, t_ours = math.inf, math.inf
    for _ in range(repeat):
        t = time.perf_counter(); raw(); t_raw = min(t_raw, time.perf_counter() - t)  # noqa: E702
        t = time.perf_counter(); ours(); t_ours = min(t_ours, time.perf_counter() - t)  # noqa: E702
    n = len(ids)
    return {"images": n, "batch_size": batch_size, "raw_s": t_raw, "reeflift_s": t_ours,
            "raw_img_per_s": n / t_raw, "reeflift_img_per_s": n / t_ours, "overhead": t_ours / t_raw - 1}


def layout_speed(survey, archs: list[str], args, device: torch.device, batch_size: int | None) -> int:
    import tempfile

    from core.detection.models import ModelSpec as Spec
    from core.detection.pretrained import torchvision_file

    min_size = args.min_size or round(args.max_size * 0.5625)
    torch.hub.set_dir(tempfile.mkdtemp(prefix="reeflift-bench-hub-"))
    for arch in archs:
        source = "coco" if torchvision_file("coco", arch) is not None else "imagenet"
        path = torchvision_file(source, arch)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(build_model(Spec(arch, 90, norm="frozen")).state_dict(), path)  # random: only its layout matters
        for rep in range(args.repeat):
            for w in ("none", source):
                cfg = TrainConfig(arch=arch, batch_size=batch_size, min_size=min_size, max_size=args.max_size,
                                  optimizer="adamw", lr=1e-3, augment=AugmentConfig(), weights=w)
                t, b = calibrate(survey, cfg, device, steps=3)
                print(f"{arch} weights={w}: {t:.2f} s/iteration at batch {b}, {args.max_size}x{min_size} "
                      f"(run {rep + 1}, load average {os.getloadavg()[0]:.1f})", flush=True)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--survey", type=Path, default=None)
    ap.add_argument("--budget-min", type=float, default=30.0, help="total training minutes, split between archs")
    ap.add_argument("--archs", default=DEFAULT_ARCHS)
    ap.add_argument("--max-size", type=int, default=640)
    ap.add_argument("--min-size", type=int, default=None, help="default: max-size * 0.5625 (16:9)")
    ap.add_argument("--batch-size", default="4", help="N, or auto (what fits the GPU; 4 on the CPU)")
    ap.add_argument("--lr", type=float, default=None,
                    help="AdamW (default 1e-3 from scratch, 1e-4 for pretrained weights)")
    ap.add_argument("--weights", default="auto", help="auto | coco | imagenet | none | PATH (as detector train)")
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda")
    ap.add_argument("--workers", type=int, default=None, help="DataLoader worker processes (default: 0 CPU, 4 CUDA)")
    ap.add_argument("--freeze-backbone-epochs", type=int, default=0)
    ap.add_argument("--layout-speed", action="store_true", help="only s/iteration: scratch vs fine-tuning layout")
    ap.add_argument("--speed-images", type=int, default=8, help="test images timed for inference")
    ap.add_argument("--speed-batch", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "detector")
    args = ap.parse_args()

    device = detector_device(args.device)
    batch_size = None if args.batch_size == "auto" else int(args.batch_size)
    survey_dir = args.survey or default_survey()
    survey = load_image_survey(survey_dir)
    archs = [a.strip() for a in args.archs.split(",") if a.strip()]
    if args.layout_speed:
        return layout_speed(survey, archs, args, device, batch_size)
    share_s = args.budget_min * 60.0 / len(archs)
    min_size = args.min_size or round(args.max_size * 0.5625)
    n_train = len(split_image_ids(survey, "train"))
    test_ids = split_image_ids(survey, "test")
    args.out.mkdir(parents=True, exist_ok=True)
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"survey {survey_dir}: {n_train} train / {len(test_ids)} test images; {where}; "
          f"{share_s / 60:.1f} min training per architecture at {args.max_size}x{min_size}", flush=True)

    rows = []
    for arch in archs:
        cfg = TrainConfig(arch=arch, epochs=1000, batch_size=batch_size, lr=args.lr, optimizer="adamw",
                          weight_decay=1e-4, warmup_iters=50, min_size=min_size, max_size=args.max_size,
                          augment=AugmentConfig(), seed=0, weights=args.weights, num_workers=args.workers,
                          freeze_backbone_epochs=args.freeze_backbone_epochs)
        resolved, _ = resolve_weights(cfg, survey.vocabulary, log=print)
        if args.lr is None:
            cfg.lr = 1e-4 if resolved.pretrained else 1e-3
        t_it, cfg.batch_size = calibrate(survey, cfg, device)
        t0 = time.perf_counter()
        iters = max(1, int(share_s * 0.95 / t_it) - 3)
        cfg.max_iterations = iters
        ckpt = args.out / f"{arch}.pt"
        res = train_detector(survey, cfg, ckpt, show_progress_bar=True, time_budget_s=share_s, device=device,
                             log=print)
        train_s = time.perf_counter() - t0
        detector = load_detector(ckpt, vocabulary=survey.vocabulary)
        dets = predict_images(detector, [(i, survey.images[i]) for i in test_ids], batch_size=args.speed_batch)
        report = evaluate_survey(survey, dets, split="test", arch=arch)
        write_report(report, args.out / arch)
        sp = speed(detector, survey, test_ids[: args.speed_images], args.speed_batch, args.repeat)
        rows.append({"arch": arch, "weights": res.weights.source if res.weights else None, "batch_size": res.batch_size,
                     "iterations": res.iterations_done, "epochs": round(res.iterations_done * res.batch_size / n_train, 2),
                     "s_per_iter": t_it, "train_s": train_s, "last_loss": res.history[-1]["loss"] if res.history else None,
                     "map": {f"{t:.1f}": report.map[t] for t in THESIS_IOUS}, "ap50": {c: report.ap[c][0.5] for c in report.class_names},
                     "speed": sp})
        print(f"{arch}: {res.iterations_done} it in {train_s:.0f} s, mAP50 {report.map[0.5] or 0:.2f}, "
              f"{sp['reeflift_img_per_s']:.2f} img/s vs raw {sp['raw_img_per_s']:.2f} (overhead {100 * sp['overhead']:+.1f}%)",
              flush=True)

    def f(v):
        return "-" if v is None else f"{v:.2f}"

    lines = [f"# Detector bench: {survey_dir.name}, {args.budget_min:g} min training budget on {where}, "
             f"input {args.max_size}x{min_size}", "",
             "| model | weights | batch | iterations (epochs) | " + " | ".join(f"mAP{round(t * 100)}" for t in THESIS_IOUS) + " |",
             "|---|---|---|---|" + "---|" * len(THESIS_IOUS)]
    for r in rows:
        lines.append(f"| {r['arch']} | {r['weights']} | {r['batch_size']} | {r['iterations']} ({r['epochs']}) | "
                     + " | ".join(f(r["map"][f"{t:.1f}"]) for t in THESIS_IOUS) + " |")
    for name, ref in THESIS_2D.items():
        lines.append(f"| thesis {name} (real data, full training) | COCO | - | - | " + " | ".join(f(v) for v in ref["map"]) + " |")
    lines += ["", "| model | reeflift img/s | raw torchvision img/s | overhead |", "|---|---|---|---|"]
    for r in rows:
        s = r["speed"]
        lines.append(f"| {r['arch']} | {s['reeflift_img_per_s']:.2f} | {s['raw_img_per_s']:.2f} | {100 * s['overhead']:+.1f}% |")
    text = "\n".join(lines) + "\n"
    print(text)
    (args.out / "bench.md").write_text(text)
    (args.out / "bench.json").write_text(json.dumps({"survey": str(survey_dir), "budget_min": args.budget_min,
                                                     "device": where, "weights": args.weights,
                                                     "max_size": args.max_size, "min_size": min_size, "rows": rows},
                                                    indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
