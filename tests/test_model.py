"""Network shapes, gradients, view-count and view-order behaviour, and the rendering rules."""

import numpy as np
import pytest
import torch

from occupancy.camera import Camera, intrinsics_from_fov
from occupancy.config import ModelConfig, load_config
from occupancy.model import build_model
from occupancy.model.cost_volume import (
    cost_volume_numpy,
    mlp_input_rows,
    point_colour_channels,
    point_colour_stats,
)
from occupancy.model.network import SourceViews, prepare_views
from occupancy.model.renderer import FUSED_MIN_ROWS_FP32, FrozenField, linear_relu, padded_rows
from occupancy.render import (
    chessboard_distance,
    composite,
    depth_rule,
    fill_off_lattice,
    image_lattice,
    march_alpha_grid,
    sample_rays,
    skip_samples,
)
from occupancy_client.protocol import look_at


@pytest.fixture(scope="module")
def tiny_net():
    torch.manual_seed(0)
    return build_model(ModelConfig.from_config(load_config("tiny"))).eval()


@pytest.fixture(scope="module", params=[{}, {"point_colour_patch_px": 1.0, "point_colour_view_share": True}])
def tiny_colour_net(request):
    """The tiny config whose renderer also reads the source colours at every point (`point_colours`): at the point's
    pixel alone, and at a 5-tap cross with the share of views that see the point."""
    cfg = load_config("tiny").updated({"model": {"point_colours": True, **request.param}})
    torch.manual_seed(0)
    return build_model(ModelConfig.from_config(cfg)).eval()


def _views(net, count, seed=0):
    rng = np.random.default_rng(seed)
    cfg = net.config
    K = intrinsics_from_fov(cfg.image_width, cfg.image_height, 65.0, cfg.image_width / 2, cfg.image_height / 2 - 1)
    cams, imgs = [], []
    for i in range(count):
        eye = np.array([-0.55, -0.2 + 0.4 * i / max(count - 1, 1), 0.5])
        cams.append(Camera(K, cfg.image_width, cfg.image_height, look_at(eye, np.array([0.0, 0.0, 0.05]))))
        imgs.append(rng.integers(0, 256, (cfg.image_height, cfg.image_width, 3), dtype=np.uint8))
    return prepare_views(cams, imgs, cfg.image_width, cfg.image_height)


def test_shapes_and_gradients(tiny_net):
    views = _views(tiny_net, 3)
    cfg = tiny_net.config
    features = tiny_net.encoder(tiny_net.normalize(views.images))
    assert features.shape == (3, 32, cfg.image_height // 4, cfg.image_width // 4)
    volume = tiny_net.encode_volume(views)
    assert volume.shape == (1, 8, *tiny_net.grid.shape)
    pts = torch.rand(100, 3) * 0.3
    sigma, rgb = tiny_net.radiance(volume, pts, torch.nn.functional.normalize(torch.randn(100, 3), dim=1))
    assert sigma.shape == (100,) and rgb.shape == (100, 3)
    assert torch.all(sigma >= 0) and torch.all((rgb >= 0) & (rgb <= 1))
    (sigma.sum() + rgb.sum()).backward()
    for name, p in tiny_net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    tiny_net.zero_grad(set_to_none=True)


def _cost_volume(net, views) -> torch.Tensor:
    """The cost volume (C, nx, ny, nz) of `views`, features from the net's own encoder."""
    features = net.encoder(net.normalize(views.images))
    return net.cost_volume(features, views.images, views.projection, views.image_size)[0]


def test_one_and_five_views_same_weights(tiny_net):
    """One set of weights for any view count, aggregated voxel by voxel: where only the first view sees a voxel, the
    five-view cost volume is the one-view cost volume exactly; five copies of one view change only the view-count
    channel (mean, variance and `seen` are those of one view); and the four other views do change the neural
    volume."""
    max_views = tiny_net.config.max_views
    with torch.no_grad():
        one, five = _views(tiny_net, 1), _views(tiny_net, 5)
        assert torch.equal(one.images[0], five.images[0]) and torch.equal(one.projection[0], five.projection[0])
        cost_1, cost_5 = _cost_volume(tiny_net, one), _cost_volume(tiny_net, five)
        count_1, count_5 = (cost_1[-1] * max_views).round(), (cost_5[-1] * max_views).round()
        only_first = (count_1 == 1) & (count_5 == 1)
        shared = (count_1 == 1) & (count_5 > 1)
        assert only_first.sum() >= 20 and shared.sum() >= 20
        torch.testing.assert_close(cost_5[:, only_first], cost_1[:, only_first], atol=1e-6, rtol=0)
        assert (cost_5[:-2, shared] - cost_1[:-2, shared]).abs().amax() > 0.05  # the other views enter the mean

        copies = SourceViews(
            one.images.repeat(5, 1, 1, 1), one.projection.repeat(5, 1, 1), one.image_size.repeat(5, 1), one.cameras * 5
        )
        cost_copies = _cost_volume(tiny_net, copies)
        torch.testing.assert_close(cost_copies[:-1], cost_1[:-1], atol=1e-5, rtol=0)
        torch.testing.assert_close(cost_copies[-1], 5 * cost_1[-1], atol=1e-6, rtol=0)

        volume_1, volume_5 = tiny_net.encode_volume(one), tiny_net.encode_volume(five)
    assert volume_1.shape == volume_5.shape == (1, 8, *tiny_net.grid.shape)
    assert (volume_5 - volume_1).abs().amax() > 0.1


@pytest.mark.parametrize("count", [1, 3, 8])
def test_the_compiled_cost_volume_is_the_modules(tiny_net, count):
    """`cost_volume_numpy` (the engine's) against `CostVolume.forward` (the network's, exported): every channel of
    every voxel, with views that see only part of the grid and, with more than one view, a camera facing away (it
    sees no voxel); on 2 threads, so that the voxels run in parts."""
    views = _views(tiny_net, count, seed=count)
    if count > 1:
        cfg, cams = tiny_net.config, list(views.cameras)
        T_world_up = look_at(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 2.0]))
        cams[-1] = Camera(cams[0].K, cfg.image_width, cfg.image_height, T_world_up)
        images = [(views.images[i].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8) for i in range(count)]
        views = prepare_views(cams, images, cfg.image_width, cfg.image_height)
    with torch.no_grad():
        features = tiny_net.encoder(tiny_net.normalize(views.images))
        expected = tiny_net.cost_volume(features, views.images, views.projection, views.image_size).numpy()
    module = tiny_net.cost_volume
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        served = cost_volume_numpy(
            features.numpy(),
            views.images.numpy(),
            views.projection.numpy(),
            views.image_size.numpy(),
            module.centers_world.numpy(),
            module.grid_shape,
            module.max_views,
        )
    finally:
        torch.set_num_threads(threads)
    assert served.shape == expected.shape and served.dtype == np.float32
    seen_by = np.rint(expected[0, -1] * module.max_views)
    assert (seen_by == 0).any() and (seen_by == count - (count > 1)).any()
    np.testing.assert_allclose(served, expected, rtol=0, atol=2e-5)


def test_a_compiled_loop_runs_where_numba_finds_no_place_for_its_cache():
    """`compiled` falls back to numba without its on-disk cache: here a function whose source is no file (numba
    refuses to cache it, as it does where no cache folder is writable)."""
    from occupancy.compiled import compiled

    namespace = {}
    exec(compile("def add_one(x):\n    return x + 1\n", "<no file>", "exec"), namespace)
    assert compiled(namespace["add_one"])(1) == 2


def test_parts_and_maps_side_by_side_cover_every_item_once_and_report_the_first_error():
    """run_in_parts (consecutive or interleaved) hands each item to exactly one part; map_side_by_side keeps the
    items' order and, where calls fail, raises the earliest item's error after every call has ended."""
    import threading
    import time

    from occupancy.compiled import map_side_by_side, run_in_parts

    torch.set_num_threads(2)
    lock = threading.Lock()

    def count(part, out):
        with lock:
            out[part] += 1

    for interleaved in (False, True):
        seen = np.zeros(5000, np.int64)
        run_in_parts(count, np.arange(5000), seen, interleaved=interleaved)
        assert (seen == 1).all()

    assert map_side_by_side(lambda x: x * x, list(range(7))) == [x * x for x in range(7)]
    ended = []

    def fail_some(i):
        time.sleep(0.02 * (3 - i) if i < 3 else 0)
        ended.append(i)
        if i in (1, 2):
            raise ValueError(f"item {i}")
        return i

    with pytest.raises(ValueError, match="item 1"):
        map_side_by_side(fail_some, list(range(4)))
    assert sorted(ended) == [0, 1, 2, 3]


def test_aggregation_invariant_to_view_order(tiny_net):
    views = _views(tiny_net, 4)
    perm = [2, 0, 3, 1]
    with torch.no_grad():
        features = tiny_net.encoder(tiny_net.normalize(views.images))
        a = tiny_net.cost_volume(features, views.images, views.projection, views.image_size)
        b = tiny_net.cost_volume(features[perm], views.images[perm], views.projection[perm], views.image_size[perm])
    assert torch.allclose(a, b, atol=1e-5)


def test_density_does_not_depend_on_view_direction(tiny_net):
    volume = tiny_net.encode_volume(_views(tiny_net, 2)).detach()
    pts = torch.rand(50, 3) * 0.3
    s1, _ = tiny_net.radiance(volume, pts, torch.tensor([[1.0, 0, 0]]).expand(50, 3))
    s2, _ = tiny_net.radiance(volume, pts, torch.tensor([[0, 0, -1.0]]).expand(50, 3))
    assert torch.equal(s1, s2)


def test_density_logit_scale_keeps_the_occupied_set_and_moves_alpha_away_from_one_half():
    torch.manual_seed(1)
    net = build_model(ModelConfig.from_config(load_config("tiny"))).eval()
    head = net.field.mlp.sigma
    with torch.no_grad():
        volume = net.encode_volume(_views(net, 2))
        pts = torch.rand(4000, 3) * torch.tensor([0.6, 0.8, 0.3]) + torch.tensor([-0.3, -0.4, 0.0])
        head.bias.zero_()  # then centre and spread the logit: alpha on both sides of 0.5, not the near-empty init
        logit = torch.log(torch.expm1(-torch.log1p(-net.alpha(volume, pts).double())))
        head.weight.mul_(3.0 / logit.std().item())
        head.bias.fill_(-3.0 * logit.median().item() / logit.std().item())
        before = net.alpha(volume, pts).double()
        net.field.mlp.scale_density_logit(2.0)
        after = net.alpha(volume, pts).double()
    assert (before < 0.45).sum() > 100 and (before > 0.55).sum() > 100
    assert torch.equal(before >= 0.5, after >= 0.5)
    faint, strong = before < 0.5, before > 0.5
    assert torch.all(after[faint] <= before[faint]) and (after[faint] < 0.9 * before[faint]).any()
    assert torch.all(after[strong] >= before[strong])
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="density logit scale"):
            net.field.mlp.scale_density_logit(bad)


@pytest.mark.parametrize("colours", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_frozen_field_is_the_field_alpha(tiny_net, tiny_colour_net, dtype, colours):
    net = tiny_colour_net if colours else tiny_net
    with torch.inference_mode():
        views = _views(net, 2)
        volume = net.encode_volume(views).float()
        pts = torch.rand(40000, 3) * torch.tensor([0.6, 0.8, 0.3]) + torch.tensor([-0.3, -0.4, 0.0])
        frozen = FrozenField(net.field, dtype).alpha(volume, pts, views)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
            ref = net.alpha(volume, pts, views).float()
    assert frozen.shape == (40000,) and frozen.dtype == torch.float32
    assert (frozen - ref).abs().max().item() < (1e-6 if dtype == torch.float32 else 2e-3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_frozen_field_pads_batches_without_changing_alpha(tiny_net, dtype):
    """Batches are padded to a few row counts (oneDNN builds a kernel per new count); a point's alpha must not
    depend on the batch it came in."""
    assert [padded_rows(n) for n in (1, 2, 3, 1000, 1024, 1025, 16383, 16384)] == [
        1,
        2,
        4,
        1024,
        1024,
        2048,
        16384,
        16384,
    ]
    frozen = FrozenField(tiny_net.field, dtype)
    with torch.inference_mode():
        views = _views(tiny_net, 2)
        volume = tiny_net.encode_volume(views).float()
        pts = torch.rand(3000, 3) * torch.tensor([0.6, 0.8, 0.3]) + torch.tensor([-0.3, -0.4, 0.0])
        whole = frozen.alpha(volume, pts, views)
        for n in (1, 5, 1025):
            part = frozen.alpha(volume, pts[:n], views)
            assert part.shape == (n,)
            assert (part - whole[:n]).abs().max().item() < (1e-6 if dtype == torch.float32 else 2e-3)


def test_frozen_field_reads_the_images_of_each_call(tiny_colour_net):
    """The channels-last copy of the source images is made once per images tensor: a call with other views reads
    those, and going back reads the first ones again, each as a field that never saw the others."""
    net = tiny_colour_net
    pts = torch.rand(2000, 3) * torch.tensor([0.6, 0.8, 0.3]) + torch.tensor([-0.3, -0.4, 0.0])
    with torch.inference_mode():
        views_a, views_b = _views(net, 2, seed=0), _views(net, 2, seed=1)
        volume = net.encode_volume(views_a).float()
        shared = FrozenField(net.field, torch.float32)
        answers = [shared.alpha(volume, pts, v) for v in (views_a, views_b, views_a)]
        fresh = [FrozenField(net.field, torch.float32).alpha(volume, pts, v) for v in (views_a, views_b)]
    assert not torch.equal(fresh[0], fresh[1])  # the colours matter to this field
    for got, want in zip(answers, (fresh[0], fresh[1], fresh[0]), strict=True):
        assert torch.equal(got, want)


def _uniform_views(colours_rgb: list[tuple[int, int, int]], width: int = 64, height: int = 48):
    """Views from x = -1 m looking along +x at (0, 0, 0), one uniformly coloured image each, side by side in y."""
    K = intrinsics_from_fov(width, height, 40.0, width / 2, height / 2)
    cams, imgs = [], []
    for i, rgb in enumerate(colours_rgb):
        eye = np.array([-1.0, 0.1 * i, 0.0])
        cams.append(Camera(K, width, height, look_at(eye, eye + np.array([1.0, 0, 0]), up=np.array([0, 0, 1.0]))))
        imgs.append(np.full((height, width, 3), rgb, np.uint8))
    return prepare_views(cams, imgs, width, height)


def test_point_colour_stats_on_hand_made_views():
    views = _uniform_views([(51, 102, 153), (102, 102, 153)])
    points = torch.tensor([[0.0, 0.05, 0.0], [0.0, -0.30, 0.0], [-2.0, 0.0, 0.0]])  # both views; the first; none
    stats = point_colour_stats(points, views.images, views.projection, views.image_size)
    assert stats.shape == (3, 6)
    torch.testing.assert_close(stats[0], torch.tensor([0.3, 0.4, 0.6, 0.01, 0.0, 0.0]), atol=1e-5, rtol=0)
    torch.testing.assert_close(stats[1], torch.tensor([0.2, 0.4, 0.6, 0.0, 0.0, 0.0]), atol=1e-5, rtol=0)
    assert torch.equal(stats[2], torch.zeros(6))


def test_point_colour_stats_at_a_cross_of_taps_with_the_view_share():
    """Two views of an image whose red channel is column / 10 (the second 0.1 brighter): the 5-tap cross at 1 px reads
    the neighbouring columns and rows, and the share counts the views whose image holds the point's projection."""
    width, height = 8, 6
    red = torch.arange(width, dtype=torch.float32).div(10).expand(height, width)
    images = torch.zeros(2, 3, height, width)
    images[0, 0], images[1, 0] = red, red + 0.1
    projection = torch.tensor([[[10.0, 0, 3, 0], [0, 10.0, 2, 0], [0, 0, 1, 0]]]).repeat(2, 1, 1)
    projection[1, 0, 2] = 3.5  # the second view sees the point 0.5 px further right
    size = torch.tensor([[width, height]] * 2, dtype=torch.float32)
    points = torch.tensor([[0.0, 0.0, 1.0], [0.42, 0.0, 1.0]])  # u = 3 and 3.5; u = 7.2 and 7.7 (off the second)
    stats = point_colour_stats(points, images, projection, size, patch_px=1.0, share_of_views=4)
    assert stats.shape == (2, point_colour_channels(1.0, True)) == (2, 31)
    red_mean, red_var = stats[:, 0:5], stats[:, 15:20]  # taps: centre, +u, -u, +v, -v
    torch.testing.assert_close(red_mean[0], torch.tensor([0.4, 0.5, 0.3, 0.4, 0.4]) - 0.025, atol=1e-5, rtol=0)
    torch.testing.assert_close(red_var[0], torch.full((5,), 0.15**2 / 4), atol=1e-6, rtol=0)
    assert stats[0, -1] == 0.5 and stats[1, -1] == 0.25
    torch.testing.assert_close(red_mean[1, 0], torch.tensor(0.8 * 0.7), atol=1e-5, rtol=0)  # column 8 reads 0
    assert stats[1, 15:30].abs().max() == 0  # one view: no variance
    single = point_colour_stats(points, images, projection, size)
    torch.testing.assert_close(single, stats[:, [0, 5, 10, 15, 20, 25]], atol=0, rtol=0)


@pytest.mark.parametrize("colours", [False, True])
def test_compiled_mlp_rows_are_the_fields_features_and_position(tiny_net, tiny_colour_net, colours):
    """`mlp_input_rows` gives the columns `NeuralField.point_features` and `normalized_position` give, at points inside
    the box, past its faces (border clamp) and behind the cameras (no colour), at the field's taps and view share."""
    net = tiny_colour_net if colours else tiny_net
    field = net.field
    views = _views(net, 3)
    with torch.inference_mode():
        volume = net.encode_volume(views).float()
        inside = torch.rand(3000, 3) * torch.tensor([0.6, 0.8, 0.3]) + torch.tensor([-0.3, -0.4, 0.0])
        outside = torch.tensor([[-0.5, 0.0, 0.1], [0.0, 0.6, -0.2], [0.31, -0.41, 0.35], [-3.0, 0.0, 0.5]])
        points = torch.cat([inside, outside])
        pos = field.normalized_position(points)
        expected = torch.cat([field.point_features(volume, pos, points, views), pos], dim=-1).numpy()
    xyzc = np.ascontiguousarray(volume[0].permute(1, 2, 3, 0).numpy())
    colour_args = (views.images.numpy(), views.projection.numpy(), views.image_size.numpy()) if colours else ()
    rows = mlp_input_rows(
        points.numpy(),
        xyzc,
        field.volume_origin.numpy(),
        field.volume_extent.numpy(),
        *colour_args,
        patch_px=field.point_colour_patch_px,
        share_of_views=field.point_colour_share_of,
    )
    assert rows.shape == expected.shape == (len(points), field.mlp.in_channels)
    np.testing.assert_allclose(rows, expected, atol=2e-5, rtol=0)
    with pytest.raises(ValueError, match="rows must be"):
        mlp_input_rows(points.numpy(), xyzc, field.volume_origin.numpy(), field.volume_extent.numpy(), rows=rows[:10])


def test_colour_field_is_invariant_to_view_order_and_runs_one_to_five_views(tiny_colour_net):
    net = tiny_colour_net
    pts = torch.rand(500, 3) * torch.tensor([0.6, 0.8, 0.3]) + torch.tensor([-0.3, -0.4, 0.0])
    with torch.no_grad():
        for v in (1, 5):
            views = _views(net, v)
            assert torch.isfinite(net.alpha(net.encode_volume(views), pts, views)).all()
        views = _views(net, 4)
        perm = [2, 0, 3, 1]
        shuffled = type(views)(
            views.images[perm], views.projection[perm], views.image_size[perm], [views.cameras[i] for i in perm]
        )
        a = net.alpha(net.encode_volume(views), pts, views)
        b = net.alpha(net.encode_volume(shuffled), pts, shuffled)
    assert torch.allclose(a, b, atol=1e-5)


def test_colour_field_needs_the_views_and_trains_through_them(tiny_colour_net):
    net = tiny_colour_net
    views = _views(net, 2)
    volume = net.encode_volume(views)
    pts = torch.rand(100, 3) * 0.3
    with pytest.raises(ValueError, match="source views"):
        net.alpha(volume, pts)
    sigma, rgb = net.radiance(volume, pts, torch.nn.functional.normalize(torch.randn(100, 3), dim=1), views)
    (sigma.sum() + rgb.sum()).backward()
    first = net.field.mlp.trunk[0]
    colour = point_colour_channels(net.config.point_colour_patch_px, net.config.point_colour_view_share)
    assert first.in_features == 8 + colour + 3
    assert colour == (6 if net.config.point_colour_patch_px == 0 else 31)
    assert torch.isfinite(first.weight.grad).all() and first.weight.grad[:, 8 : 8 + colour].abs().sum() > 0
    net.zero_grad(set_to_none=True)


def test_volume_lookups_stay_float32_under_bf16_autocast(tiny_net):
    """Under bf16 autocast (training) the U-Net's volume is bf16; its trilinear lookup must not round the positions
    to bf16, so training reads the volume where inference does."""
    volume = torch.randn(1, 8, *tiny_net.grid.shape)
    pts = torch.rand(2000, 3) * torch.tensor([0.6, 0.8, 0.3]) + torch.tensor([-0.3, -0.4, 0.0])
    pos = tiny_net.field.normalized_position(pts)
    exact = tiny_net.field.sample_volume(volume.bfloat16().float(), pos)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        looked_up = tiny_net.field.sample_volume(volume.bfloat16(), pos)
    assert looked_up.dtype == torch.float32
    torch.testing.assert_close(looked_up, exact, atol=1e-6, rtol=0)


def test_fused_linear_relu_matches_linear_then_relu():
    """Below and from FUSED_MIN_ROWS_FP32 rows (F.linear, then oneDNN's fused kernel where there is one)."""
    w, b = torch.randn(64, 11), torch.randn(64)
    with torch.inference_mode():
        for rows in (300, FUSED_MIN_ROWS_FP32):
            x = torch.randn(rows, 11)
            torch.testing.assert_close(linear_relu(x, w, b), torch.relu(torch.nn.functional.linear(x, w, b)))
        x = torch.randn(300, 11)
        xb, wb, bb = x.bfloat16(), w.bfloat16(), b.bfloat16()
        torch.testing.assert_close(linear_relu(xb, wb, bb), torch.relu(torch.nn.functional.linear(xb, wb, bb)))


def test_depth_rule_on_hand_made_profiles():
    t = torch.arange(6, dtype=torch.float32)[None].repeat(4, 1) * 0.01
    alpha = torch.tensor(
        [
            [0, 0, 1.0, 1, 0, 0],  # sharp surface at sample 2
            [0, 0.2, 0.2, 0.2, 0, 0],  # cumulative 0.6 reached at sample 3
            [0.1, 0.1, 0.1, 0.1, 0.05, 0.0],  # never reaches 0.5 (0.45)
            [0.5, 0, 0, 0, 0, 0],  # exactly 0.5 at the first sample
        ]
    )
    t_hit, hit = depth_rule(alpha, t)
    assert hit.tolist() == [True, True, False, True]
    assert t_hit[0] == pytest.approx(0.02) and t_hit[1] == pytest.approx(0.03) and t_hit[3] == 0.0
    assert torch.isnan(t_hit[2])


def test_composite_uses_background_for_remaining_transmittance():
    alpha = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.5, 0.0]])
    rgb = torch.ones(3, 2, 3)
    bg = torch.zeros(3, 3)
    color, opacity = composite(alpha, rgb, bg)
    assert torch.allclose(opacity, torch.tensor([0.0, 1.0, 0.5]))
    assert torch.allclose(color[:, 0], torch.tensor([0.0, 1.0, 0.5]))


def test_samples_use_fixed_spacing_inside_the_box(tiny_net):
    grid = tiny_net.grid
    origins = np.array([[-1.0, 0.0, 0.1], [-1.0, 0.0, 5.0]])
    dirs = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    s = sample_rays(origins, dirs, grid, 0.01)
    t = s.t[0][s.valid[0]]
    assert torch.allclose(t[1:] - t[:-1], torch.full_like(t[1:], 0.01), atol=1e-5)
    assert t[0] == pytest.approx(0.7 + 0.005, abs=1e-5)  # enters at x = -0.3
    assert not s.valid[1].any()


def test_march_alpha_grid_finds_a_wall():
    from occupancy.grid import WorkspaceGrid

    grid = WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), 0.01)
    alpha = torch.zeros(grid.shape)
    alpha[40:, :, :] = 1.0  # occupied for x >= 0.1
    origins = np.array([[-1.0, 0.0, 0.15]])
    dirs = np.array([[1.0, 0.0, 0.0]])
    t_hit, hit, t_exit = march_alpha_grid(alpha, grid, origins, dirs, 0.005)
    assert hit.all()
    # alpha crosses 0.5 at the wall x = 0.1 (t = 1.1); the D rule hits within one sample past it
    assert 1.1 - 0.005 <= float(t_hit[0]) <= 1.1 + 0.0075
    assert float(t_exit[0]) == pytest.approx(1.3, abs=1e-5)


def _ball_field(points_world: torch.Tensor) -> torch.Tensor:
    """A sharp analytic alpha field: a 6 cm ball at (0.05, 0, 0.1) with a 4 mm soft rim."""
    r = torch.linalg.norm(points_world - torch.tensor([0.05, 0.0, 0.1]), dim=-1)
    return torch.sigmoid((0.06 - r) / 0.002)


def _camera_rays(count: int):
    rng = np.random.default_rng(1)
    eye = np.array([-0.6, 0.1, 0.5])
    targets = np.array([0.05, 0.0, 0.1]) + rng.uniform(-0.12, 0.12, (count, 3))
    dirs = targets - eye
    return np.broadcast_to(eye, dirs.shape).copy(), dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


def test_march_with_the_exact_field_gives_the_per_sample_d_rule():
    """Grid lookups where the grid is settled, the field near the surface: D matches the D rule on the field's
    alpha at every ray sample to a hundredth of a millimetre, ray by ray; the grid alone (1 cm) is off by more."""
    from occupancy.grid import WorkspaceGrid

    grid = WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), 0.01)
    alpha = _ball_field(torch.from_numpy(grid.centers()).float()).view(grid.shape)
    origins, dirs = _camera_rays(2000)
    samples = sample_rays(origins, dirs, grid, 0.005)
    ref_alpha = torch.where(samples.valid, _ball_field(samples.points), torch.zeros(()))
    t_ref, hit_ref = depth_rule(ref_alpha, samples.t)
    assert 200 < int(hit_ref.sum()) < 2000  # some rays hit the ball, some miss it
    t_hit, hit, _ = march_alpha_grid(alpha, grid, origins, dirs, 0.005, _ball_field)
    assert (hit != hit_ref).sum() <= 0.005 * len(hit)
    both = hit & hit_ref
    assert (t_hit[both] - t_ref[both]).abs().mean() <= 1e-5
    t_grid, hit_grid, _ = march_alpha_grid(alpha, grid, origins, dirs, 0.005)
    both = hit_grid & hit_ref
    assert (t_grid[both] - t_ref[both]).abs().mean() > 5e-4


def test_later_rounds_collecting_past_the_grids_estimate_change_no_depth(monkeypatch):
    """A field fainter than its grid (half the ball's alpha) keeps rays live for rounds; how many samples the later
    rounds collect past the grid's estimate (per ray, or shared among the live rays) changes how many rounds there
    are, never where a ray hits."""
    from occupancy import render
    from occupancy.grid import WorkspaceGrid

    grid = WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), 0.01)
    alpha = _ball_field(torch.from_numpy(grid.centers()).float()).view(grid.shape)
    origins, dirs = _camera_rays(2000)
    answers, rounds = [], []
    for later, round_points in ((0, 0), (1, 0), (4, 0), (1, render.EXACT_ROUND_POINTS), (0, 10**6)):
        monkeypatch.setattr(render, "EXACT_PAST_ESTIMATE_LATER", later)
        monkeypatch.setattr(render, "EXACT_ROUND_POINTS", round_points)
        calls = []

        def faint(points, calls=calls):
            calls.append(len(points))
            return 0.5 * _ball_field(points)

        answers.append(march_alpha_grid(alpha, grid, origins, dirs, 0.005, faint)[0].numpy())
        rounds.append(len(calls))
    assert rounds[0] > rounds[2] >= 2 and np.isfinite(answers[0]).sum() > 200
    assert rounds[1] > rounds[3] >= 2 and rounds[4] < rounds[0]  # few live rays: fewer, larger rounds
    for other in answers[1:]:
        np.testing.assert_array_equal(other, answers[0])


def _d_rule_on_all_lookups(alpha, grid, origins, dirs, spacing=0.005):
    """The D rule on trilinear lookups of `alpha` at every ray sample at once: what marching must reproduce."""
    samples = sample_rays(origins, dirs, grid, spacing)
    pos = (samples.points - torch.tensor(grid.origin).float()) / torch.tensor(
        np.asarray(grid.shape) * grid.voxel_size
    ).float() * 2 - 1
    look = torch.nn.functional.grid_sample(
        alpha[None, None], pos.flip(-1).view(1, -1, 1, 1, 3), padding_mode="border", align_corners=False
    ).view(samples.valid.shape)
    return depth_rule(look * samples.valid, samples.t)


def test_windowed_march_equals_one_pass_over_all_samples():
    """Marching a few samples at a time with early stops gives the D rule on all trilinear lookups at once."""
    from occupancy.grid import WorkspaceGrid

    grid = WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), 0.01)
    torch.manual_seed(0)
    alpha = torch.rand(grid.shape) ** 8 * 0.04  # sparse, low alpha: rays accumulate over many windows
    origins, dirs = _camera_rays(500)
    t_ref, hit_ref = _d_rule_on_all_lookups(alpha, grid, origins, dirs)
    t_hit, hit, _ = march_alpha_grid(alpha, grid, origins, dirs, 0.005)
    assert hit_ref.any() and (~hit_ref).any()
    assert torch.equal(hit, hit_ref)
    assert torch.allclose(t_hit[hit], t_ref[hit_ref], atol=1e-5)


def test_march_skips_empty_space_without_changing_d():
    """Sparse blobs in an exactly empty grid: jumping over samples far from every active voxel gives the D rule
    on all trilinear lookups, and rays that thread between blobs accumulate alpha from several of them."""
    from occupancy.grid import WorkspaceGrid

    grid = WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), 0.01)
    rng = np.random.default_rng(3)
    alpha = torch.zeros(grid.shape)
    for c in rng.integers((5, 5, 3), (55, 75, 27), (40, 3)):
        alpha[c[0] - 2 : c[0] + 2, c[1] - 2 : c[1] + 2, c[2] - 2 : c[2] + 2] = float(rng.uniform(0.05, 0.3))
    origins, dirs = _camera_rays(1500)
    t_ref, hit_ref = _d_rule_on_all_lookups(alpha, grid, origins, dirs)
    assert 100 < int(hit_ref.sum()) < 1400
    t_hit, hit, _ = march_alpha_grid(alpha, grid, origins, dirs, 0.005)
    assert torch.equal(hit, hit_ref)
    assert torch.allclose(t_hit[hit], t_ref[hit_ref], atol=1e-5)


@pytest.mark.parametrize("spacing", [0.005, 0.01, 0.003])
def test_skipped_samples_read_only_inactive_voxels(spacing):
    """Every sample a jump passes over, in any direction, reads 8 inactive voxels in its trilinear lookup."""
    rng = np.random.default_rng(4)
    shape = np.array((20, 24, 16))
    active = torch.from_numpy(rng.random(tuple(shape)) < 0.004)
    skip = skip_samples(active, 0.01, spacing).numpy()
    starts = rng.uniform(-0.5, shape - 0.5, (3000, 3))  # index space: voxel i's centre at i
    dirs = rng.normal(size=(3000, 3))
    dirs *= spacing / 0.01 / np.linalg.norm(dirs, axis=1, keepdims=True)
    jumps = skip[tuple(np.rint(np.clip(starts, 0, shape - 1)).astype(int).T)].astype(int)
    assert jumps.max() > 4
    for p, d, jump in zip(starts, dirs, jumps, strict=True):
        for m in range(jump):
            u = np.clip(p + m * d, 0, shape - 1)
            lo = np.floor(u).astype(int)
            corners = [np.minimum(lo + c, shape - 1) for c in np.ndindex(2, 2, 2)]
            assert not any(active[tuple(c)] for c in corners)


@pytest.mark.parametrize("threads", [1, 2])
def test_chessboard_distance_is_scipys(threads):
    from scipy import ndimage

    rng = np.random.default_rng(5)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for _ in range(300):
            shape = tuple(int(n) for n in rng.integers(1, 13, 3))
            active = rng.random(shape) < rng.choice([0.002, 0.02, 0.1, 0.5])
            active.flat[rng.integers(active.size)] = True
            expected = ndimage.distance_transform_cdt(~active, metric="chessboard")
            np.testing.assert_array_equal(chessboard_distance(active), expected)
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("shape", [(7, 9), (6, 8), (1, 5), (2, 2)])
def test_image_lattice_puts_every_other_pixel_between_marched_ones(shape):
    lattice = image_lattice(*shape)
    assert lattice[0, 0] and lattice[-1, -1] and lattice[0, -1] and lattice[-1, 0]
    rows, cols = lattice.any(1), lattice.any(0)
    assert np.array_equal(lattice, rows[:, None] & cols[None, :])
    for on in (rows, cols):  # an off-lattice row or column lies between two marched ones
        off = np.flatnonzero(~on)
        assert on[off - 1].all() and on[off + 1].all()


def _plane_depth(height, width):
    """z-depth (H, W) of the plane z = 0.8 + 0.1 x + 0.05 y (camera frame) through a pinhole of f = 10 px centred on
    (5.5, 4): z = 0.8 / (1 - 0.1 xn - 0.05 yn), so 1 / z is linear in the pixel."""
    yn, xn = np.meshgrid((np.arange(height) - 4.0) / 10.0, (np.arange(width) - 5.5) / 10.0, indexing="ij")
    return 0.8 / (1.0 - 0.1 * xn - 0.05 * yn), xn, yn


@pytest.mark.parametrize("shape", [(9, 12), (8, 11), (1, 7), (7, 1), (2, 3), (3, 2)])
def test_fill_off_lattice_interpolates_one_plane_exactly(shape):
    plane, _, _ = _plane_depth(*shape)
    lattice = image_lattice(*shape)
    z = np.where(lattice, plane, np.nan)
    assert not fill_off_lattice(z, 0.05).any()
    np.testing.assert_allclose(z, plane, rtol=1e-12)


def test_fill_off_lattice_leaves_edges_and_holes_to_the_march():
    height, width = 9, 12
    plane, xn, yn = _plane_depth(height, width)
    lattice = image_lattice(height, width)
    scene = plane.copy()
    scene[:, 7:] = np.nan  # the surface ends: beyond it the rays miss
    scene[:4, :4] = 1.0 / (1.0 - 0.1 * xn[:4, :4] - 0.05 * yn[:4, :4])  # a step of about 20 cm to another plane
    z = np.where(lattice, scene, np.nan)
    undecided = fill_off_lattice(z, 0.05)
    marched_or_undecided = lattice | undecided
    assert undecided[:, 7].any() and undecided[3, :4].any() and undecided[:4, 3].any()
    assert np.isnan(z[:, 9:][~marched_or_undecided[:, 9:]]).all()  # between misses: a miss
    decided = ~marched_or_undecided & np.isfinite(z)
    np.testing.assert_allclose(z[decided], scene[decided], rtol=1e-12)  # on one plane, each side of the step
    assert (decided[:4, :3].any(), decided[5:, :6].any()) == (True, True)


def test_chessboard_distance_refuses_a_grid_without_an_active_voxel():
    with pytest.raises(ValueError, match="at least one True voxel"):
        chessboard_distance(np.zeros((3, 4, 5), bool))


def test_point_sampling_split_over_threads_matches_one_batch():
    from occupancy.model.renderer import sample_points

    torch.manual_seed(0)
    volume = torch.randn(1, 8, 15, 20, 9)
    zyx = torch.rand(10_001, 3) * 2.2 - 1.1  # some outside the volume: border padding
    one = (
        torch.nn.functional.grid_sample(volume, zyx.view(1, -1, 1, 1, 3), padding_mode="border", align_corners=False)
        .view(8, -1)
        .t()
    )
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        split = sample_points(volume, zyx)
    finally:
        torch.set_num_threads(threads)
    assert split.shape == (10_001, 8)
    torch.testing.assert_close(split, one, rtol=0, atol=1e-6)


@pytest.mark.parametrize("fine_shape", [(10, 8, 6), (9, 7, 5)])
def test_settled_upsampling_reads_exactly_the_eight_coarse_neighbours(fine_shape):
    """A fine voxel at coarse index i / 2 - 0.25 reads floor(.) and the next coarse voxel (clamped) per axis;
    it is settled exactly when those 8 values are all clearly free or all clearly occupied."""
    from occupancy.render import CERTAIN_FREE, CERTAIN_OCCUPIED, settled_upsampling

    rng = np.random.default_rng(0)
    coarse_shape = tuple((n + 1) // 2 for n in fine_shape)
    coarse = torch.from_numpy(rng.choice([0.0, 0.5, 1.0], size=coarse_shape, p=[0.6, 0.1, 0.3])).float()
    got = settled_upsampling(coarse, fine_shape).numpy()
    c = coarse.numpy()
    for idx in np.ndindex(*fine_shape):
        lo = [int(np.floor(i / 2 - 0.25)) for i in idx]
        block = c[tuple(slice(None) for _ in idx)]
        for axis, (first, n) in enumerate(zip(lo, coarse_shape, strict=True)):
            picks = np.clip([first, first + 1], 0, n - 1)
            block = np.take(block, picks, axis=axis)
        want = bool((block < CERTAIN_FREE).all() or (block > CERTAIN_OCCUPIED).all())
        assert got[idx] == want, idx


def test_prepare_views_crops_a_far_wide_view_to_the_workspace_and_leaves_a_framing_view_whole():
    """A view whose image holds the workspace box with room to spare is cropped to the box's window before the
    resize: the box's corners then span most of the model image, and every pixel keeps its colour at the projection
    of the same world point; a view that the box overflows is the same with and without the workspace."""
    from occupancy.grid import WorkspaceGrid

    box = WorkspaceGrid((-0.3, -0.4, 0.0), (0.3, 0.4, 0.3), 0.02)
    corners = np.array([[x, y, z] for x in (-0.3, 0.3) for y in (-0.4, 0.4) for z in (0.0, 0.3)])
    width, height = 192, 108
    wide = Camera(intrinsics_from_fov(1280, 720, 100.0, 640, 360), 1280, 720,
                  look_at(np.array([-1.1, 0.0, 0.7]), np.array([0.0, 0.0, 0.1])))  # fmt: skip
    u, v = np.meshgrid(np.arange(1280), np.arange(720))
    image = np.stack([u % 256, v % 256, (u // 256) * 32 + v // 256], axis=-1).astype(np.uint8)  # pixel coordinates
    cropped = prepare_views([wide], [image], width, height, box)
    whole = prepare_views([wide], [image], width, height)
    span = [np.ptp(c.project(corners)[0], axis=0) / [width, height] for c in (cropped.cameras[0], whole.cameras[0])]
    assert np.all(span[0] > 0.8) and np.all(span[0] > 1.5 * span[1])
    centre = np.array([[0.0, 0.0, 0.1]])  # the same world point: the same source pixel's colour in both
    for views in (cropped, whole):
        (uc, vc) = np.round(views.cameras[0].project(centre)[0][0]).astype(int)
        colour = views.images[0, :, vc, uc].numpy() * 255
        (us, vs) = wide.project(centre)[0][0]
        assert abs(colour[0] - us % 256) < 12 and abs(colour[1] - vs % 256) < 12
    framing = Camera(intrinsics_from_fov(384, 216, 65.0, 192, 107), 384, 216,
                     look_at(np.array([-0.45, 0.0, 0.45]), np.array([0.0, 0.0, 0.05])))  # fmt: skip
    rgb = np.random.default_rng(0).integers(0, 256, (216, 384, 3), dtype=np.uint8)
    a, b = prepare_views([framing], [rgb], width, height, box), prepare_views([framing], [rgb], width, height)
    assert torch.equal(a.images, b.images) and torch.equal(a.projection, b.projection)
