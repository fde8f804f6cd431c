"""The console table of ``pomona eval recognition``: the headline beside the paper's Table 3, then each
breakdown that was asked for (the same figures as the JSON report)."""

from __future__ import annotations

from services.offline.recognition.scoring import IOU_MATCH, PAPER_TABLE3, SIZE_BINS_PX, SURFACE_TOL_M


def print_report(out: dict, source: str) -> None:
    print_headline(out, source)
    print_breakdown(out)
    print_large_frames(out)
    print_no_apples(out)
    print_near(out)
    print_scales(out)


def print_headline(out: dict, source: str) -> None:
    print(
        f"\nDasnet recognition on {source}: {out['images']} images, {out['instances']} apples, IoU >= {IOU_MATCH}"
    )
    print(f"{'metric':<22}{'ours':>8}{'paper T3':>10}")
    rows = [
        ("F1", out["f1"], PAPER_TABLE3["f1"]),
        ("recall", out["recall"], PAPER_TABLE3["recall"]),
        ("precision (accuracy)", out["precision"], PAPER_TABLE3["accuracy"]),
        ("IoU_mask", out["iou_mask"], PAPER_TABLE3["iou_mask"]),
    ]
    for name, ours, paper in rows:
        print(f"{name:<22}{'n/a' if ours is None else f'{ours:.3f}':>8}{paper:>10.3f}")
    if out["iou_mask_box_ellipse_baseline"] is not None:
        print(
            f"IoU_mask of the ellipse inscribed in each predicted box (baseline): "
            f"{out['iou_mask_box_ellipse_baseline']:.3f}"
        )
    if "lookalikes" in out:
        la = out["lookalikes"]
        print(
            "look-alikes fired on (pasted, a detection at IoU >= 0.3): "
            + ", ".join(
                f"{k} {v['fired']}/{v['pasted']} ({v['rate']:.3f})"
                for k, v in la.items()
                if isinstance(v, dict)
            )
        )
    if out["mask_points_on_apple"] is not None:
        print(
            f"mask depth pixels within {SURFACE_TOL_M * 1000:.0f} mm of the apple's true sphere: "
            f"{out['mask_points_on_apple']:.3f} (the ellipse in the same box: "
            f"{out['mask_points_on_apple_box_ellipse_baseline']:.3f})"
        )
    if "by_photo" in out and out["by_photo"]["photos"]:
        bp = out["by_photo"]
        lo, hi = bp["f1_interval_90_by_photo"]
        print(
            f"by source photo ({bp['photos']} photos): F1 90 % interval {lo:.3f}-{hi:.3f} (resampling photos), "
            f"median photo {bp['f1_median_of_photos']:.3f}, worst {bp['f1_worst_photo'][0]} "
            f"{bp['f1_worst_photo'][1]:.3f}"
        )
    if "sweep" in out:
        for t, v in out["sweep"].items():
            print(f"  threshold {t}: P {v['precision']:.3f} R {v['recall']:.3f} F1 {v['f1']:.3f}")


def print_breakdown(out: dict) -> None:
    bd = out["breakdown_at_threshold"]
    print(
        "recall by apple size (sqrt box area, px): "
        + ", ".join(
            f"{k}: {v['recall']:.3f} (n={v['n']})"
            for k, v in bd["recall_by_size_px"].items()
            if v["recall"] is not None
        )
    )
    if "recall_on_border" in bd and bd["recall_on_border"]["recall"] is not None:
        print(
            f"recall on the image border {bd['recall_on_border']['recall']:.3f} (n={bd['recall_on_border']['n']}), "
            f"interior {bd['recall_interior']['recall']:.3f} (n={bd['recall_interior']['n']})"
        )
    fpb = bd["false_positives"]
    print(
        f"false positives {fpb['n']}: near misses IoU 0.3-0.5 {fpb['iou_0.3_0.5_near_miss']}, "
        f"IoU 0.1-0.3 {fpb['iou_0.1_0.3']}, background (IoU < 0.1) {fpb['iou_below_0.1_background']}"
    )


def print_large_frames(out: dict) -> None:
    if "large_frames" in out:
        lf = out["large_frames"]
        bins = list(lf["reference"]["recall_by_size_px"])
        print("recall by apple size, images as they are vs composed into larger frames:")
        print(f"{'frame':<12}" + "".join(f"{b:>11}" for b in bins) + f"{'max |d|':>9}")

        def fmt(v):
            return f"{v['recall']:.3f}" if v["recall"] is not None else "-"

        print(f"{'as is':<12}" + "".join(f"{fmt(lf['reference']['recall_by_size_px'][b]):>11}" for b in bins))
        for key, r in lf.items():
            if key == "reference":
                continue
            print(
                f"{key:<12}"
                + "".join(f"{fmt(r['recall_by_size_px'][b]):>11}" for b in bins)
                + f"{r['max_abs_delta']:>9.3f}"
                + ("  (within 0.03)" if r["within_0.03"] else "  (NOT within 0.03)")
            )
        for key, r in lf.items():
            cb, ci = r.get("recall_on_crop_border"), r.get("recall_interior")
            if cb and ci and cb["recall"] is not None and ci["recall"] is not None:
                print(
                    f"  {key}: apples on their crop's border {cb['recall']:.3f} (n={cb['n']}), "
                    f"interior {ci['recall']:.3f} (n={ci['n']})"
                )


def print_no_apples(out: dict) -> None:
    if "no_apples" in out:
        na = out["no_apples"]
        print(
            f"no-apple frames ({na['folder']}): {na['false_positives']} false positives in {na['frames']} "
            f"frames = {na['false_positives_per_frame']:.2f} per frame (target <= 0.1)"
        )


def print_near(out: dict) -> None:
    if "near" in out:
        print("near apples (images upscaled into larger frames): recall by apple size")
        bins = [f"{lo}-{hi}" for lo, hi in SIZE_BINS_PX]
        print(f"{'zoom':<18}{'P':>7}{'R':>7}{'F1':>7}" + "".join(f"{b:>10}" for b in bins))
        for key, r in out["near"].items():
            cells = "".join(
                f"{r['recall_by_size_px'][b]['recall']:>10.3f}"
                if r["recall_by_size_px"][b]["recall"] is not None
                else f"{'-':>10}"
                for b in bins
            )
            print(f"{key:<18}{r['precision']:>7.3f}{r['recall']:>7.3f}{r['f1']:>7.3f}" + cells)
            print(f"{'  n':<39}" + "".join(f"{r['recall_by_size_px'][b]['n']:>10}" for b in bins))


def print_scales(out: dict) -> None:
    inf = out.get("inference", {})
    if "scale_choices" in inf:
        print(
            f"scale policy {inf['scale_policy']}: {inf['scale_choices']}, mean scale {inf['mean_first_scale']:.3f}"
        )
