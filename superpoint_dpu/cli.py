"""The ``superpoint-dpu`` command."""
import argparse
import sys
from pathlib import Path
from typing import List, Optional

from .runtime.errors import SuperPointDpuError


def _detector_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=("torch", "onnx"), default="torch", help="network backend (default torch)")
    parser.add_argument("--model", type=Path, help="ONNX model for --backend onnx (default: export the weights)")
    parser.add_argument("--weights", type=Path, help="weights file (default: $SUPERPOINT_DPU_WEIGHTS or the built-in)")
    parser.add_argument("--softmax", choices=("ps", "ps-sparse", "dpu"), default="ps", help="softmax placement")
    parser.add_argument("--threshold", type=float, default=0.015, help="detection threshold (default 0.015)")
    parser.add_argument("--nms-radius", type=int, default=4, help="NMS radius in pixels (default 4)")
    parser.add_argument("--max-keypoints", type=int, default=1000, help="keep the N best points; 0 = all (default 1000)")


def _pipeline(args, descriptors: bool = True):
    from .runtime.pipeline import SuperPoint

    return SuperPoint(args.backend, weights=args.weights, model=args.model, softmax=args.softmax,
                      threshold=args.threshold, nms_radius=args.nms_radius,
                      max_keypoints=args.max_keypoints or None, descriptors=descriptors)


def cmd_weights(args) -> int:
    from .models.weights import load_superpoint

    _, info = load_superpoint(args.weights)
    print(f"path:    {info.path}\nsource:  {info.source}\nlayout:  {info.layout}\nsha256:  {info.sha256}")
    print(f"input:   {info.file_in_channels} channel(s) in the file"
          + (", folded to 1 (sum over input channels)" if info.folded else ""))
    return 0


def cmd_export(args) -> int:
    from .models.export import export_onnx
    from .models.weights import load_superpoint

    network, info = load_superpoint(args.weights)
    report = export_onnx(network, args.out, args.height, args.width,
                         metadata={"weights_sha256": info.sha256, "weights_source": info.source})
    print(f"wrote {args.out} ({args.height}x{args.width}, {info.layout} layout); "
          f"max relative difference to PyTorch: semi {report['semi']:.2e}, desc {report['desc']:.2e}")
    return 0


def _plot_path(base: Path, index: int, count: int, image: str) -> Path:
    return base if count == 1 else base.with_name(f"{base.stem}-{index}-{Path(image).stem}{base.suffix}")


def cmd_detect(args) -> int:
    from .evaluation.drawing import draw_keypoints
    from .runtime.io import read_image, write_image_atomic, write_json_atomic

    sp = _pipeline(args, descriptors=args.descriptors)
    results = []
    for k, name in enumerate(args.images):
        image = read_image(name)
        feats = sp.detect(image)
        entry = {"image": str(name), "height": feats.image_size[0], "width": feats.image_size[1],
                 "keypoints": feats.keypoints.tolist(), "scores": feats.scores.tolist()}
        if args.descriptors:
            entry["descriptors"] = feats.descriptors.tolist()
        results.append(entry)
        t = feats.timings
        print(f"{name}: {len(feats)} keypoints ({feats.backend}, softmax {feats.softmax}); backend "
              f"{1e3 * t['backend']:.1f} ms, post-processing "
              f"{1e3 * (t['softmax'] + t['nms'] + t['descriptors']):.2f} ms")
        if args.plot:
            path = write_image_atomic(_plot_path(args.plot, k, len(args.images), name),
                                      draw_keypoints(image, feats.keypoints))
            print(f"  keypoints drawn in {path}")
    if args.json:
        write_json_atomic(args.json, results)
        print(f"wrote {args.json}")
    return 0


def cmd_match(args) -> int:
    from .evaluation.demo import match_pair
    from .evaluation.drawing import draw_matches
    from .evaluation.homography import read_homography
    from .runtime.io import read_image, write_image_atomic, write_json_atomic

    sp = _pipeline(args)
    image1, image2 = read_image(args.image1), read_image(args.image2)
    h = read_homography(args.homography) if args.homography else None
    row = match_pair(sp, image1, image2, h)
    f1, f2 = row["features"]
    line = f"{len(f1)} / {len(f2)} keypoints, {row['matches']} mutual-nearest-neighbour matches"
    if h is not None:
        line += f"; within 1 px: {row['precision@1px']:.3f}, within 3 px: {row['precision@3px']:.3f}"
    print(line)
    if args.plot:
        correct = row["errors"] <= 3.0 if h is not None else None
        write_image_atomic(args.plot, draw_matches(image1, image2, f1.keypoints, f2.keypoints, row["pairs"], correct))
        print(f"matches drawn in {args.plot}")
    if args.json:
        out = {"image1": str(args.image1), "image2": str(args.image2), "keypoints": row["keypoints"],
               "matches": row["pairs"].tolist(), "points1": f1.keypoints[row["pairs"][:, 0]].tolist(),
               "points2": f2.keypoints[row["pairs"][:, 1]].tolist()}
        out.update({k: row[k] for k in ("precision@1px", "precision@3px") if k in row})
        write_json_atomic(args.json, out)
        print(f"wrote {args.json}")
    return 0


def cmd_demo(args) -> int:
    from .evaluation.demo import format_demo, run_demo

    summary = run_demo(args.pair, args.out, args.weights)
    print(format_demo(summary))
    print(f"summary in {Path(args.out) / 'demo.json'}")
    return 0


def cmd_bench_postprocess(args) -> int:
    from .evaluation.bench_postprocess import format_table, network_outputs, run_bench
    from .evaluation.data import sample_path
    from .runtime.io import write_json_atomic

    image = args.image or sorted(sample_path("tum_fr2_desk").glob("*.png"))[0]
    outputs = network_outputs(image, args.height, args.width, args.weights)
    result = run_bench(outputs, str(image), repeats=args.repeats, rounds=args.rounds)
    print(format_table(result))
    write_json_atomic(args.json, result.to_dict())
    print(f"wrote {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="superpoint-dpu", description="SuperPoint for the KV260 DPU, and its PC emulation")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("weights", help="fetch/resolve the weights; print path, layout and hash")
    p.add_argument("--weights", type=Path)
    p.set_defaults(func=cmd_weights)

    p = sub.add_parser("export", help="export the raw-head network to ONNX at a fixed size")
    p.add_argument("--height", type=int, required=True)
    p.add_argument("--width", type=int, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--weights", type=Path)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("detect", help="detect keypoints (and descriptors) in images")
    p.add_argument("images", nargs="+")
    _detector_options(p)
    p.add_argument("--descriptors", action="store_true", help="also write the descriptors to the JSON")
    p.add_argument("--json", type=Path)
    p.add_argument("--plot", type=Path)
    p.set_defaults(func=cmd_detect)

    p = sub.add_parser("match", help="match two images (precision with a ground-truth homography)")
    p.add_argument("image1")
    p.add_argument("image2")
    _detector_options(p)
    p.add_argument("--homography", type=Path, help="3x3 text file H with x2 ~ H x1 (HPatches H_1_k)")
    p.add_argument("--json", type=Path)
    p.add_argument("--plot", type=Path)
    p.set_defaults(func=cmd_match)

    p = sub.add_parser("demo", help="the whole FP32 pipeline on the bundled image pair")
    p.add_argument("--pair", type=Path, help="a folder with 1.*, 2.* and H_1_2 (default: tests/data/boat_gf)")
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument("--weights", type=Path)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("bench", help="benchmarks")
    bench = p.add_subparsers(dest="bench", required=True)
    b = bench.add_parser("postprocess", help="our post-processing against the original demo's, same run")
    b.add_argument("--height", type=int, default=480)
    b.add_argument("--width", type=int, default=640)
    b.add_argument("--image", type=Path, help="a real image (default: a bundled TUM frame)")
    b.add_argument("--weights", type=Path)
    b.add_argument("--repeats", type=int, default=10, help="timed runs per round (default 10)")
    b.add_argument("--rounds", type=int, default=5, help="alternating rounds (default 5)")
    b.add_argument("--json", type=Path, default=Path("out/bench_postprocess.json"))
    b.set_defaults(func=cmd_bench_postprocess)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except SuperPointDpuError as exc:
        print(f"superpoint-dpu: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("superpoint-dpu: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
