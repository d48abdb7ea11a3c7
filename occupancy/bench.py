"""`occupancy bench`: latency of the engine's standard request, its speed-up over the reference path, ONNX vs torch.

A benchmark prints figures; it asserts nothing. The standard request: 3 source views as PNG bytes (left eye at the
right, mid and left head poses) at the model size, the full workspace at 1 cm with state, alpha and visibility,
one 320x240 depth map (head RGB-D camera, mid pose) and 10k query points. It is timed repeated on one scene, and
once each on other eval scenes and source settings, as a server sees requests. Each speed-up over the reference
path (the MLP in fp32 at every voxel and every ray sample) compares a reference request with the fast request run
just before it. Where the model folder has a distilled density head, the pairs are repeated against the reference
of the renderer MLP it was distilled from, which shows the head's lever; where the fast path's MLP runs in bf16,
against a bf16 reference, which separates the bf16 lever from the others. With `against`, another model folder (a
distilled network's teacher, the release before) serves the same request in turn with this one, stage by stage
(`in_turn`: each folder first in every other pair).
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from occupancy.camera import Camera
from occupancy.compiled import map_side_by_side
from occupancy.data import DataError, SettingUnavailable, head_pose_index, load_dataset, load_split, setting_cameras
from occupancy.engine import OccupancyEngine, SourceView, decode_image
from occupancy.model_files import DEFAULT_MODEL_DIR
from occupancy.precision import autocast

STAGES = ("decode", "preprocess", "encoder", "volume", "voxels", "visibility", "depth", "queries")


CPU_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16")  # what the kernels use


def cpu_description() -> str:
    """The CPU's model name, core count and which of CPU_FLAGS it has, from /proc/cpuinfo."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "unknown CPU"
    name = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")), "?")
    flags = set(next((line.split(":", 1)[1].split() for line in info.splitlines() if line.startswith("flags")), []))
    has = [f for f in CPU_FLAGS if f in flags]
    lacks = [f for f in CPU_FLAGS if f not in flags]
    return f"{name}, {os.cpu_count()} cores; flags: {' '.join(has) or '-'}; lacks: {' '.join(lacks) or '-'}"


def matmul_gflops(size: int = 2048, repeats: int = 10) -> float:
    """GFLOP/s of a size x size fp32 matrix product in torch on its current threads: how fast the host runs now
    (shared hosts drift; the bench prints it at its start and end)."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    for _ in range(2):
        a @ b
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * size**3 * repeats / (time.perf_counter() - t0) / 1e9


def _stats(values: list[float]) -> str:
    a = np.asarray(values)
    return f"median {np.median(a):8.1f} ms   p95 {np.percentile(a, 95):8.1f} ms"


def png_views(scene, names: list[str]) -> list[tuple[bytes, Camera]]:
    """The source views of a request as it arrives: PNG bytes and camera, per view."""
    return [
        (cv2.imencode(".png", cv2.cvtColor(scene.rgb(n), cv2.COLOR_RGB2BGR))[1].tobytes(), scene.camera(n))
        for n in names
    ]


def decoded(views: list[tuple[bytes, Camera]]) -> list[SourceView]:
    """`png_views` decoded as the service decodes a request's images (side by side)."""
    items = [(data, ("views", i, "image")) for i, (data, _) in enumerate(views)]
    images = map_side_by_side(lambda item: decode_image(*item), items)
    return [SourceView(rgb, cam) for rgb, (_, cam) in zip(images, views, strict=True)]


def standard_request(engine: OccupancyEngine, views, depth_cam, points, reference: bool = False):
    """Run the standard request once from PNG views (`png_views`); returns timing_ms per stage plus 'total', the
    1 cm state grid and the depth map."""
    t0 = time.perf_counter()
    sources = decoded(views)
    decode_ms = 1000 * (time.perf_counter() - t0)
    scene = engine.encode(sources)
    scene.timing_ms["decode"] = decode_ms
    vox = engine.voxels(
        scene, voxel_size=0.01, encodings=("state_u8", "alpha_f16", "visibility_u8"), reference=reference
    )
    depth = engine.depth(scene, depth_cam, reference=reference)
    engine.query(scene, points, reference=reference)
    timing = dict(scene.timing_ms)
    timing["total"] = 1000 * (time.perf_counter() - t0)
    timing["mlp_points"] = scene.mlp_points
    return timing, vox.state, depth.depth_m


BENCH_SCENES = 12  # the standard request on the first, the varied requests on the others
# the standard request is timed after this many seconds of it: a new process's first requests ran slower (the first
# 10 of 60 at 182 against 150-160 ms median after them, in one of two processes)
WARM_UP_S = 3.0


def bench_scenes(data: str | None, workdir: Path) -> tuple[list, str]:
    """The scenes the bench runs on and where they come from: up to BENCH_SCENES eval scenes of `data` (all its
    scenes where it has no eval split or an empty one), or with `data` None one scene simulated into `workdir`
    with the shipped rig (needs the sim extra). DataError when `data` holds no scene."""
    if data is None:
        try:
            import pybullet  # noqa: F401
        except ImportError:
            raise DataError("--data", "not given, and simulating a scene needs the sim extra (pybullet)") from None
        # in a process of its own, so that the simulator's memory stays out of the bench's peak RSS
        simulate = [sys.executable, "-m", "occupancy_cli", "simulate", "--out", str(workdir), "--scenes", "1"]
        done = subprocess.run([*simulate, "--seed", "0", "--workers", "1"], capture_output=True, text=True, timeout=600)
        if done.returncode != 0:
            raise DataError("--data", f"not given, and simulating a scene failed: {done.stderr.strip()[-500:]}")
        return load_dataset(workdir, "all"), "one scene simulated with the shipped rig (seed 0)"
    splits = load_split(data)
    split = "eval" if splits.get("eval") else "all"
    scenes = load_dataset(data, split, limit=BENCH_SCENES)
    if not scenes:
        raise DataError(Path(data) / "split.json", "lists no scene; occupancy bench needs at least one")
    return scenes, f"{data}, {'eval' if split == 'eval' else 'all'} scenes"


DEPTH_SIZE = (320, 240)  # the standard request's depth map, width x height


def standard_inputs(engine: OccupancyEngine, scene) -> tuple[list[tuple[bytes, Camera]], Camera, np.ndarray]:
    """The standard request's inputs on `scene`: its source views as PNG bytes (`request_cameras`, `png_views`),
    its depth camera and its 10k query points (m, world), uniform in the engine's workspace (seed 0)."""
    names, depth_cam = request_cameras(scene)
    lo, hi = np.asarray(engine.workspace.bounds_min), np.asarray(engine.workspace.bounds_max)
    return png_views(scene, names), depth_cam, np.random.default_rng(0).uniform(lo, hi, (10_000, 3))


def request_cameras(scene, setting: str = "left_lmr") -> tuple[list[str], Camera]:
    """Source camera names and the depth camera of the standard request on `scene`: the eval `setting`'s views and
    the head RGB-D camera at the mid pose on the simulated rig; on any other rig its first three cameras (by name)
    and its first RGB-D camera (else the first source camera), resized to DEPTH_SIZE."""
    try:
        names = setting_cameras(scene, setting)
        return names, scene.camera(scene.find("head_rgbd", head_pose_index(scene, "mid"))[0])
    except (IndexError, KeyError, SettingUnavailable):
        names = sorted(scene.cameras)[:3]
        rgbd = [n for n in sorted(scene.cameras) if scene.cameras[n].role in ("head_rgbd", "static_rgbd")]
        return names, scene.camera((rgbd or names)[0]).resized(*DEPTH_SIZE)


def run_bench(
    model_dir: str | None,
    data: str | None,
    runs: int = 10,
    threads: int | None = None,
    precision: str = "auto",
    onnx_precision: str = "auto",
    against: str | None = None,
) -> None:
    """Print the bench's figures for the model in `model_dir` (None: the shipped model) on the scenes of `data`
    (`bench_scenes`; None: one simulated scene, in a temporary folder removed at the end); with `against`, also
    the same request served in turn by that model folder."""
    with tempfile.TemporaryDirectory(prefix="occupancy-bench-") as workdir:
        scenes, source = bench_scenes(data, Path(workdir))
        _run_bench(
            Path(model_dir) if model_dir else DEFAULT_MODEL_DIR,
            scenes,
            source,
            runs,
            threads,
            precision,
            onnx_precision,
            Path(against) if against else None,
        )


def _run_bench(
    model_dir: Path,
    scenes: list,
    source: str,
    runs: int,
    threads: int | None,
    precision: str,
    onnx_precision: str,
    against: Path | None,
) -> None:
    engine = OccupancyEngine(model_dir, threads=threads, precision=precision, onnx_precision=onnx_precision)
    scene = scenes[0]
    request, depth_cam, points = standard_inputs(engine, scene)
    views = decoded(request)
    print(f"model {engine.manifest['name']} {engine.manifest['version']} from {model_dir}")
    print(
        f"precision of the renderer MLP: {engine.precision}; onnxruntime serves {engine.served_graphs}; "
        f"threads: {engine.threads}; "
        f"sample spacing {1000 * engine.sample_spacing:.0f} mm; scene {scene.root.name} of {source}"
    )
    print(f"CPU: {cpu_description()}")
    threads_now = torch.get_num_threads()
    print(f"matmul (2048x2048 fp32, {threads_now} torch threads) at the start: {matmul_gflops():.0f} GFLOP/s")
    print(f"OpenMP wait policy: {os.environ.get('OMP_WAIT_POLICY', 'unset (the workers spin between stages)')}")

    warm_up_until = time.perf_counter() + WARM_UP_S
    warm_ups = 0
    while warm_ups == 0 or time.perf_counter() < warm_up_until:
        standard_request(engine, request, depth_cam, points)
        warm_ups += 1
    fast = [standard_request(engine, request, depth_cam, points)[0] for _ in range(runs)]
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\nstandard request, fast path ({runs} runs, after {warm_ups} warm-up requests):")
    for stage in (*STAGES, "total"):
        print(f"  {stage:11s} {_stats([t.get(stage, 0.0) for t in fast])}")
    print(f"  peak RSS    {rss_mb:.0f} MiB")
    varied = _varied_requests(engine, scenes[1:], points)
    if varied:
        print(
            f"  the same request shape over {len(varied)} other scenes and source settings, each once "
            f"(as a server sees them): total {_stats(varied)}"
        )
    else:
        print("  (no other scene to vary the request over: the dataset has one)")
    _depth_alone(engine, views, depth_cam, runs)

    pair_count = max(3, runs // 2)
    teacher = None
    if engine.field.density_head is not None:
        # the same request with the renderer MLP the head was distilled from, in turn with the head: its lever
        teacher = OccupancyEngine(
            model_dir, threads=threads, precision=precision, onnx_precision=onnx_precision, density_head=False
        )
        print(f"  in turn with the renderer MLP's own density (the head's teacher), {runs} pairs:")
        stages = ("voxels", "visibility", "depth", "queries")
        in_turn(engine, teacher, request, depth_cam, points, runs, stages, ("head", "MLP"))
    if against is not None:
        other = OccupancyEngine(against, threads=threads, precision=precision, onnx_precision=onnx_precision)
        print(
            f"  in turn with {other.manifest['name']} {other.manifest['version']} from {against} "
            f"(its {other.onnx_precision} graphs), {runs} pairs:"
        )
        in_turn(engine, other, request, depth_cam, points, runs, STAGES, ("this", "other"))
    _speed_ups(engine, request, views, depth_cam, points, pair_count, runs)
    if teacher is not None:
        # the same pairs against the reference of the renderer MLP the head was distilled from
        _speed_ups(engine, request, views, depth_cam, points, pair_count, runs, teacher)
    if engine.reference_precision != engine.precision:
        # the same pairs with the reference MLP in the fast path's precision: the levers besides bf16
        same = OccupancyEngine(
            model_dir,
            threads=threads,
            precision=engine.precision,
            onnx_precision=onnx_precision,
            reference_precision=engine.precision,
        )
        _speed_ups(same, request, views, depth_cam, points, pair_count, runs)

    _onnx_vs_torch(engine, model_dir, views, runs)

    print(
        f"\nlatency vs number of views (encode + 1 cm state grid; a scene is built from at most "
        f"{engine.scene_views} of them, engine.scene_views):"
    )
    pool = scene.find("eye_left") + scene.find("eye_right") or sorted(scene.cameras)
    medians, used = {}, {}
    for v in (1, 2, 3, 5, 8):
        step = max(len(pool) // v, 1)
        vs = [SourceView(scene.rgb(n), scene.camera(n)) for n in (pool[(i * step) % len(pool)] for i in range(v))]
        times = []
        for _ in range(max(3, runs // 2)):
            t0 = time.perf_counter()
            encoded = engine.encode(vs)
            engine.voxels(encoded, voxel_size=0.01)
            times.append(1000 * (time.perf_counter() - t0))
        medians[v], used[v] = float(np.median(times)), len(encoded.source_indices)
        print(f"  V={v} ({used[v]} in the scene): {_stats(times)}")
    print(f"  V=8 minus V=1: {medians[8] - medians[1]:.1f} ms ({(medians[8] - medians[1]) / 7:.1f} ms per extra view)")
    widest = max(v for v in medians if used[v] == v)
    if widest > 1:
        print(
            f"  V={widest} minus V=1, every view in the scene: {medians[widest] - medians[1]:.1f} ms "
            f"({(medians[widest] - medians[1]) / (widest - 1):.1f} ms per extra view)"
        )
    print("\nlatency vs resolution (3 views, encode + state grid):")
    for size in (0.02, 0.01, 0.005):
        times = []
        for _ in range(max(3, runs // 2)):
            t0 = time.perf_counter()
            g = engine.voxels(engine.encode(views), voxel_size=size)
            times.append(1000 * (time.perf_counter() - t0))
        print(f"  {100 * size:.1f} cm ({np.prod(g.grid.shape)} voxels): {_stats(times)}")
    print(f"\nmatmul (2048x2048 fp32) at the end: {matmul_gflops():.0f} GFLOP/s")


def in_turn(engine: OccupancyEngine, other: OccupancyEngine, request, depth_cam, points, runs: int, stages, labels):
    """Print the stage times of `engine` and `other` (labelled `labels`) on the standard request over `runs` pairs,
    each pair one run of each, `engine` first in even pairs and `other` first in odd ones (neither always runs
    right after the other), and the median of the pairs' ratios."""
    standard_request(other, request, depth_cam, points)  # warm-up
    pairs = []
    for i in range(runs):
        first, second = (engine, other) if i % 2 == 0 else (other, engine)
        a = standard_request(first, request, depth_cam, points)[0]
        b = standard_request(second, request, depth_cam, points)[0]
        pairs.append((a, b) if i % 2 == 0 else (b, a))
    mine, theirs_label = labels
    for stage in (*stages, "total"):
        ours, theirs = [a[stage] for a, _ in pairs], [b[stage] for _, b in pairs]
        ratio = np.median([b / a for a, b in zip(ours, theirs, strict=True)])
        print(
            f"    {stage:11s} {mine} median {np.median(ours):7.1f} ms, {theirs_label} median "
            f"{np.median(theirs):7.1f} ms; {theirs_label} / {mine} {ratio:.3f}x"
        )


def _speed_ups(
    engine: OccupancyEngine,
    request,
    views,
    depth_cam,
    points,
    pair_count: int,
    runs: int,
    reference_engine: OccupancyEngine | None = None,
) -> None:
    """Print the reference path's stage times, its speed-ups against the fast path and the fast against the
    reference results of the last pair; `request` as PNG views (`png_views`), `views` the same decoded. The
    reference runs on `reference_engine` (default: `engine`)."""
    ref_engine = reference_engine or engine
    # each reference request right after a fast one, so that every ratio compares two requests seconds apart:
    # this machine's speed drifts by 20 % and more within minutes
    pairs = [
        (
            standard_request(engine, request, depth_cam, points),
            standard_request(ref_engine, request, depth_cam, points, reference=True),
        )
        for _ in range(pair_count)
    ]
    ref = [r[0] for _, r in pairs]

    def density_of(e: OccupancyEngine) -> str:
        return "the density head" if e.field.density_head is not None else "the renderer MLP"

    print(
        f"\nreference path (MLP in {ref_engine.reference_precision} at every voxel and every ray sample, density from "
        f"{density_of(ref_engine)}; fast path MLP in {engine.precision}, density from {density_of(engine)}; "
        f"{pair_count} runs):"
    )
    for stage in ("voxels", "depth", "queries", "total"):
        print(f"  {stage:11s} {_stats([t.get(stage, 0.0) for t in ref])}")

    def speed_up(stage: str) -> str:
        ratios = [r[0][stage] / f[0][stage] for f, r in pairs]
        return f"median {np.median(ratios):.1f}x (pairs: {', '.join(f'{x:.1f}' for x in ratios)})"

    print(
        f"  speed-up of the standard request, each reference run against the fast run just before it: "
        f"{speed_up('total')}"
    )
    fast_points, ref_points = pairs[-1][0][0]["mlp_points"], ref[-1]["mlp_points"]
    print(
        f"  renderer MLP points per request: reference {ref_points}, fast {fast_points} "
        f"({ref_points / max(fast_points, 1):.0f}x fewer)"
    )
    print(f"  speed-up of the voxels stage within those requests: {speed_up('voxels')}")
    fast_vox, ref_vox = _voxels_alone(engine, ref_engine, views, runs)
    print(
        f"  the voxel output alone (1 cm state + alpha of a new request, fast and dense MLP at every voxel in turn, "
        f"{runs} runs each): fast {_stats(fast_vox)}, dense {_stats(ref_vox)}; speed-up "
        f"{np.median(ref_vox) / np.median(fast_vox):.1f}x"
    )

    (_, state_fast, depth_fast), (_, state_ref, depth_ref) = pairs[-1]
    occ_fast, occ_ref = state_fast == 1, state_ref == 1
    union = np.logical_or(occ_fast, occ_ref).sum()
    both = np.isfinite(depth_fast) & np.isfinite(depth_ref)
    print(
        f"  fast vs reference, same request: occupied IoU "
        f"{np.logical_and(occ_fast, occ_ref).sum() / max(union, 1):.4f}; depth mean |diff| "
        f"{1000 * np.abs(depth_fast - depth_ref)[both].mean():.3f} mm over {both.sum()} pixels where both hit, "
        f"hit/no-hit disagreement on {np.mean(np.isfinite(depth_fast) != np.isfinite(depth_ref)):.2%} of pixels"
    )


def _voxels_alone(
    engine: OccupancyEngine, ref_engine: OccupancyEngine, views, runs: int
) -> tuple[list[float], list[float]]:
    """ms of the 1 cm state + alpha grid of a freshly encoded request, fast (`engine`) and reference
    (`ref_engine`) in turn, `runs` each."""
    times: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(runs):
        for reference, e in ((False, engine), (True, ref_engine)):
            scene = e.encode(views)
            e.voxels(scene, voxel_size=0.01, encodings=("state_u8", "alpha_f16"), reference=reference)
            times[reference].append(scene.timing_ms["voxels"])
    return times[False], times[True]


def _depth_alone(engine: OccupancyEngine, views, depth_cam: Camera, runs: int) -> None:
    """Print the standard depth map of one encoded request as served (its lattice first where its pixels are fine
    enough, `OccupancyEngine.lattice_spacing`) and with every pixel marched, in turn over `runs` pairs: ms and MLP
    points of each, and how far the maps differ."""
    scene = engine.encode(views)
    engine.depth_field(scene)  # the grid both read, built before either is timed
    spacing_mm = 1000 * engine.lattice_spacing(depth_cam)
    served = "its lattice first" if engine.depth_lattice(depth_cam) else "every pixel: its pixels too coarse"
    ways = {
        "lattice": lambda: engine.depth(scene, depth_cam).depth_m,
        "every pixel": lambda: engine.depth_every_pixel(scene, depth_cam),
    }
    times: dict[str, list[float]] = {name: [] for name in ways}
    points, maps = {}, {}
    for i in range(runs):
        for name in list(ways) if i % 2 == 0 else list(ways)[::-1]:
            before = scene.mlp_points
            t0 = time.perf_counter()
            maps[name] = ways[name]()
            times[name].append(1000 * (time.perf_counter() - t0))
            points[name] = scene.mlp_points - before
    lattice, every = maps["lattice"], maps["every pixel"]
    both = np.isfinite(lattice) & np.isfinite(every)
    ratio = np.median(np.divide(times["every pixel"], times["lattice"]))
    print(
        f"  the depth map alone, in turn ({runs} pairs; its lattice's rays {spacing_mm:.1f} mm apart at most in the "
        f"workspace): "
        f"as served ({served}) median "
        f"{np.median(times['lattice']):.1f} ms, {points['lattice']} MLP points; every pixel marched median "
        f"{np.median(times['every pixel']):.1f} ms, {points['every pixel']} points; every pixel / as served "
        f"{ratio:.2f}x; the maps {1000 * np.abs(lattice - every)[both].mean():.3f} mm apart where both hit, "
        f"hit/no-hit disagreement on {100 * np.mean(np.isfinite(lattice) != np.isfinite(every)):.3f}% of pixels"
    )


def _varied_requests(engine: OccupancyEngine, scenes: list, points: np.ndarray) -> list[float]:
    """Total ms of the standard request on `scenes`, left eye L+M+R and the eye pair, each once: repeating one
    request hides the costs of new array sizes (oneDNN builds kernels per size)."""
    totals = []
    for scene in scenes:
        for setting in ("left_lmr", "stereo_mid"):
            names, depth_cam = request_cameras(scene, setting)
            request = png_views(scene, names)
            totals.append(standard_request(engine, request, depth_cam, points)[0]["total"])
    return totals


def _onnx_vs_torch(engine: OccupancyEngine, model_dir: Path, views, runs: int) -> None:
    from occupancy.model import load_checkpoint
    from occupancy.model.network import prepare_views

    ckpt = model_dir / "model.pt"
    if not ckpt.exists():
        print(f"\n(no {ckpt}: skipping onnxruntime vs torch)")
        return
    net, _ = load_checkpoint(ckpt)
    cfg = net.config
    cameras, images = [v.camera for v in views], [v.image_rgb for v in views]
    sv = prepare_views(cameras, images, cfg.image_width, cfg.image_height, net.grid)
    norm = net.normalize(sv.images)
    inputs = {"images": sv.images.numpy(), "projection": sv.projection.numpy(), "image_size": sv.image_size.numpy()}

    def timed(fn):
        fn()
        out = []
        for _ in range(runs):
            t0 = time.perf_counter()
            fn()
            out.append(1000 * (time.perf_counter() - t0))
        return out

    with torch.inference_mode():
        feats = net.encoder(norm)
        t_enc = timed(lambda: net.encoder(norm))
        t_vol = timed(lambda: net.unet(net.cost_volume(feats, sv.images, sv.projection, sv.image_size)))
    print(f"\nexported parts, 3 views (served in onnxruntime {engine.onnx_precision}):")
    feeds = {"encoder.onnx": {"images": norm.numpy()}, "volume.onnx": {"features": feats.numpy(), **inputs}}
    for name, feed in feeds.items():
        # the fp32 graph, and the int8 copy that serves it where there is one
        for file in sorted({name, engine.onnx_file(name, "fp32"), engine.onnx_file(name, "int8")}):
            session = engine.onnx_session_of(engine.model_dir / file)
            times = timed(lambda s=session, f=feed: s.run(None, f))
            print(f"  {file:22s} onnxruntime {_stats(times)}")
    served = timed(lambda: engine.neural_volume(feats.numpy(), **inputs))
    unet = f"{engine.onnx_files['volume.onnx']}'s U-Net"
    print(f"  volume as served: the compiled cost volume, then {unet} {_stats(served)}")
    print(f"  encoder, torch fp32          {_stats(t_enc)}")
    print(f"  volume, torch fp32           {_stats(t_vol)}")
    if engine.precision == "bf16":  # what torch's bf16 would give these parts (served by onnxruntime)
        with torch.inference_mode(), autocast("bf16", torch.device("cpu")):
            b_enc = timed(lambda: net.encoder(norm))
            b_vol = timed(lambda: net.unet(net.cost_volume(feats, sv.images, sv.projection, sv.image_size)))
        print(f"  torch under bf16 autocast, not served: encoder {_stats(b_enc)} | volume {_stats(b_vol)}")
