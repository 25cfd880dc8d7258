"""iDispNet (PSMNet for instance disparity): size, shapes, sign convention, regression and loss."""
from __future__ import annotations

import pytest
import torch

import networks.idispnet as idispnet
from networks.idispnet import (
    IDispNet,
    IDispNetConfig,
    IDispOutput,
    build_cost_volume,
    count_parameters,
    linear_upsample_matrix,
    masked_smooth_l1,
    soft_argmin,
    trilinear_upsample,
)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """The tests are tiny; one thread avoids oversubscribing a shared machine (restored after)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)

# PSMNet's stacked-hourglass model as its authors' training script counts it.
PSMNET_PARAMETERS = 5_224_768


@pytest.fixture(scope="module")
def tiny() -> tuple[IDispNetConfig, IDispNet]:
    torch.manual_seed(0)
    config = IDispNetConfig.tiny()
    return config, IDispNet.from_config(config)


def stereo_pair(batch: int = 2, size: int = 32, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 3, size, size, generator=g), torch.randn(batch, 3, size, size, generator=g)


def test_paper_config_has_psmnet_parameter_count() -> None:
    model = IDispNet.from_config(IDispNetConfig.paper())  # build only: no forward at 224 px
    n = count_parameters(model)
    assert n == PSMNET_PARAMETERS
    assert abs(n - 5.2e6) / 5.2e6 < 0.01
    assert count_parameters(model, trainable_only=True) == n


def test_smaller_profiles_are_smaller() -> None:
    paper, demo, tiny = (
        count_parameters(IDispNet.from_config(c))
        for c in (IDispNetConfig.paper(), IDispNetConfig.demo(), IDispNetConfig.tiny())
    )
    assert tiny < demo < paper / 20


@pytest.mark.parametrize("train", [True, False])
def test_forward_shapes_and_range(tiny: tuple[IDispNetConfig, IDispNet], train: bool) -> None:
    config, model = tiny
    model.train(train)
    left, right = stereo_pair()
    with torch.set_grad_enabled(train):
        out = model(left, right)
    model.train()
    assert isinstance(out, IDispOutput)
    assert out.disparity.shape == (2, 32, 32)
    assert len(out.stages) == (config.hourglasses if train else 1)
    assert all(s.shape == (2, 32, 32) for s in out.stages)
    assert out.stages[-1] is out.disparity
    assert out.probability.shape == (2, config.num_disparities, 32, 32)
    torch.testing.assert_close(out.probability.sum(1), torch.ones(2, 32, 32))
    for s in out.stages:
        assert torch.isfinite(s).all()
        assert (s >= config.min_disp).all() and (s < config.max_disp).all()


def test_eval_regresses_the_last_stage_alone_to_the_same_bytes(tiny: tuple[IDispNetConfig, IDispNet]) -> None:
    config, model = tiny
    model.eval()
    try:
        with torch.no_grad():
            last = model(*stereo_pair(seed=3))
            every = model(*stereo_pair(seed=3), every_stage=True)
    finally:
        model.train()
    assert len(last.stages) == 1 and len(every.stages) == config.hourglasses
    assert torch.equal(last.disparity, every.disparity)
    assert torch.equal(last.probability, every.probability)
    # the earlier stages differ from the last: skipping them is not a no-op
    assert not torch.equal(every.stages[0], every.disparity)


def test_training_step_reaches_every_parameter(tiny: tuple[IDispNetConfig, IDispNet]) -> None:
    config, model = tiny
    model.zero_grad()
    left, right = stereo_pair(seed=2)
    out = model(left, right)
    loss = masked_smooth_l1(out, torch.zeros(2, 32, 32), torch.ones(2, 32, 32, dtype=torch.bool), config.loss_weights)
    loss.backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None]
    assert not missing
    model.zero_grad()


def test_bins_are_a_buffer_over_the_signed_range(tiny: tuple[IDispNetConfig, IDispNet]) -> None:
    config, model = tiny
    assert "regression.bins" in dict(model.named_buffers())
    torch.testing.assert_close(model.bins, torch.arange(config.min_disp, config.max_disp, dtype=torch.float32))
    # Quarter-resolution candidates are every fourth bin, starting at min_disp.
    assert [4 * d for d in model.quarter_shifts] == model.bins[::4].tolist()


def test_soft_argmin_of_a_delta_picks_the_bin(tiny: tuple[IDispNetConfig, IDispNet]) -> None:
    _, model = tiny
    d = model.bins.numel()
    index = torch.tensor([[0, 3], [d // 2, d - 1]])  # (B=2, H=1, W=2) -> bins picked per pixel
    probability = torch.nn.functional.one_hot(index, d).permute(0, 2, 1).unsqueeze(2).float()  # (2, D, 1, 2)
    picked = soft_argmin(probability, model.bins)
    assert picked.shape == (2, 1, 2)
    torch.testing.assert_close(picked.squeeze(1), model.bins[index])
    # Two equal halves land in between.
    half = torch.zeros(1, d, 1, 1)
    half[0, [2, 5]] = 0.5
    torch.testing.assert_close(soft_argmin(half, model.bins), (model.bins[2:3] + model.bins[5:6]).view(1, 1, 1) / 2)


@pytest.mark.parametrize("shape, size", [((2, 8, 28, 28), (32, 112, 112)),  # the demo's RoI regression
                                         ((1, 5, 7, 9), (17, 30, 41)),  # ratios that are not whole
                                         ((1, 3, 4, 4), (3, 2, 9)),  # one axis kept, one shrunk
                                         ((1, 1, 1, 2), (4, 3, 5))])  # a single slice repeated
def test_trilinear_upsample_is_torchs_trilinear_interpolation(shape, size) -> None:
    x = torch.randn(*shape, dtype=torch.float64, generator=torch.Generator().manual_seed(4), requires_grad=True)
    ours = trilinear_upsample(x, size)
    torch_s = torch.nn.functional.interpolate(x[:, None], size=size, mode="trilinear", align_corners=False)[:, 0]
    torch.testing.assert_close(ours, torch_s, rtol=0, atol=1e-12)
    weights = torch.randn(ours.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    (grad_ours,) = torch.autograd.grad((ours * weights).sum(), x)
    (grad_torch,) = torch.autograd.grad((torch_s * weights).sum(), x)
    torch.testing.assert_close(grad_ours, grad_torch, rtol=0, atol=1e-12)


def test_linear_upsample_matrix_keeps_constants_and_doubles_as_torch_does() -> None:
    m = linear_upsample_matrix(8, 4, torch.float64)
    torch.testing.assert_close(m.sum(1), torch.ones(8, dtype=torch.float64))
    # align_corners=False, factor 2: output i samples input (i + 0.5) / 2 - 0.5, clamped at both ends.
    expected = torch.tensor([[1, 0, 0, 0], [0.75, 0.25, 0, 0], [0.25, 0.75, 0, 0], [0, 0.75, 0.25, 0],
                             [0, 0.25, 0.75, 0], [0, 0, 0.75, 0.25], [0, 0, 0.25, 0.75], [0, 0, 0, 1]],
                            dtype=torch.float64)
    torch.testing.assert_close(m, expected)
    with pytest.raises(ValueError, match="positive"):
        linear_upsample_matrix(0, 4)


def test_the_channels_last_aggregation_computes_what_the_default_layout_does(
        tiny: tuple[IDispNetConfig, IDispNet], monkeypatch: pytest.MonkeyPatch) -> None:
    _, model = tiny
    left, right = stereo_pair()
    layouts: list[bool] = []  # whether the first 3D layer's input is channels-last, per forward
    hook = model.aggregation.stem0[0][0].register_forward_pre_hook(
        lambda _, args: layouts.append(args[0].is_contiguous(memory_format=torch.channels_last_3d)))
    was_training = model.training
    model.eval()
    with torch.no_grad():
        fast = model(left, right).disparity
        monkeypatch.setattr(idispnet, "AGGREGATION_MEMORY_FORMAT", torch.contiguous_format)
        plain = model(left, right).disparity
    model.train(was_training)
    hook.remove()
    assert layouts == [True, False]  # the switch reaches the 3D layers
    torch.testing.assert_close(fast, plain, rtol=0, atol=1e-4)


@pytest.mark.parametrize("s", [3, -2])
def test_cost_volume_sign_convention(s: int) -> None:
    """Left column x is paired with right column x - d: a right view right(x) = left(x + s) matches at d = s."""
    torch.manual_seed(3)
    w = 10
    scene = torch.randn(1, 2, 4, w + 2 * abs(s))
    left = scene[..., abs(s) : abs(s) + w]
    right = scene[..., abs(s) + s : abs(s) + s + w]  # right(x) = left(x + s), i.e. left(x) = right(x - s)
    shifts = list(range(-4, 5))
    volume = build_cost_volume(left, right, shifts)
    assert volume.shape == (1, 4, len(shifts), 4, w)
    lo, hi = max(s, 0), w + min(s, 0)  # columns whose partner x - s lies inside the right view
    halves = volume[:, :, shifts.index(s)]
    torch.testing.assert_close(halves[:, :2, :, lo:hi], halves[:, 2:, :, lo:hi])
    assert (halves[..., :lo] == 0).all() and (halves[..., hi:] == 0).all()
    for d in shifts:  # other candidates do not match
        if d != s:
            other = volume[:, :, shifts.index(d), :, 4:6]
            assert not torch.allclose(other[:, :2], other[:, 2:])


def _loss_and_grads(model: IDispNet, out: IDispOutput, target, mask, weights):
    loss = masked_smooth_l1(out, target, mask, weights)
    params = [p for p in model.parameters()]
    return loss, torch.autograd.grad(loss, params, retain_graph=True)


def test_masked_loss_ignores_non_mask_pixels(tiny: tuple[IDispNetConfig, IDispNet]) -> None:
    config, model = tiny
    left, right = stereo_pair(seed=4)
    out = model(left, right)
    g = torch.Generator().manual_seed(5)
    target = torch.rand(2, 32, 32, generator=g) * 12 - 6
    mask = torch.rand(2, 32, 32, generator=g) > 0.6
    loss_a, grads_a = _loss_and_grads(model, out, target, mask, config.loss_weights)
    changed = torch.where(mask, target, torch.full_like(target, 1e6))
    changed[0, ~mask[0]] = float("nan")
    loss_b, grads_b = _loss_and_grads(model, out, changed, mask, config.loss_weights)
    assert torch.equal(loss_a, loss_b)
    assert all(torch.equal(a, b) for a, b in zip(grads_a, grads_b))
    assert loss_a > 0


def test_masked_loss_is_the_weighted_mean_over_mask_pixels(tiny: tuple[IDispNetConfig, IDispNet]) -> None:
    config, model = tiny
    out = model(*stereo_pair(seed=6))
    target = torch.zeros(2, 32, 32)
    mask = torch.zeros(2, 32, 32, dtype=torch.bool)
    mask[1, 3:9, 5:7] = True
    expected = sum(
        w * torch.nn.functional.smooth_l1_loss(s[mask], target[mask]) for w, s in zip(config.loss_weights, out.stages)
    )
    torch.testing.assert_close(masked_smooth_l1(out, target, mask, config.loss_weights), expected)


def test_masked_loss_with_empty_mask_is_zero_and_differentiable(tiny: tuple[IDispNetConfig, IDispNet]) -> None:
    config, model = tiny
    out = model(*stereo_pair(seed=7))
    target = torch.full((2, 32, 32), float("nan"))
    loss, grads = _loss_and_grads(model, out, target, torch.zeros(2, 32, 32, dtype=torch.bool), config.loss_weights)
    assert loss.item() == 0.0 and loss.requires_grad
    assert all(torch.isfinite(g).all() and (g == 0).all() for g in grads)


def test_masked_loss_rejects_bad_inputs(tiny: tuple[IDispNetConfig, IDispNet]) -> None:
    config, model = tiny
    out = model(*stereo_pair(seed=8))
    target, mask = torch.zeros(2, 32, 32), torch.ones(2, 32, 32, dtype=torch.bool)
    with pytest.raises(ValueError, match="weights"):
        masked_smooth_l1(out, target, mask, (1.0,))
    with pytest.raises(ValueError, match="bool"):
        masked_smooth_l1(out, target, mask.float(), config.loss_weights)
    with pytest.raises(ValueError, match="finite"):
        masked_smooth_l1(out, torch.full_like(target, float("inf")), mask, config.loss_weights)


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="multiple of 4"):
        IDispNetConfig(min_disp=-46, max_disp=50)
    with pytest.raises(ValueError, match="multiple of 16"):
        IDispNetConfig(min_disp=-48, max_disp=40)
    with pytest.raises(ValueError, match="empty"):
        IDispNetConfig(min_disp=8, max_disp=8)
    with pytest.raises(ValueError, match="loss_weights"):
        IDispNetConfig(hourglasses=2)
    assert IDispNetConfig.paper().num_disparities == 96
    assert IDispNetConfig.demo().roi_size == 112


def test_input_size_must_divide_by_16(tiny: tuple[IDispNetConfig, IDispNet]) -> None:
    _, model = tiny
    x = torch.zeros(1, 3, 24, 32)
    with pytest.raises(ValueError, match="multiples of 16"):
        model(x, x)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_runs_on_cuda(tiny: tuple[IDispNetConfig, IDispNet]) -> None:
    config, _ = tiny
    model = IDispNet.from_config(config).cuda()
    left, right = (t.cuda() for t in stereo_pair())
    out = model(left, right)
    assert out.disparity.device.type == "cuda" and out.disparity.shape == (2, 32, 32)


def test_eval_takes_a_single_crop(tiny: tuple[IDispNetConfig, IDispNet]) -> None:
    _, model = tiny
    model.eval()
    left, right = stereo_pair(batch=1, seed=9)
    with torch.no_grad():
        out = model(left, right)
    model.train()
    assert out.disparity.shape == (1, 32, 32) and torch.isfinite(out.disparity).all()


def test_the_network_learns_eight_rois() -> None:
    """Issue 6's learnability check: on 8 stereo RoIs of known instance disparity, training drives
    the masked loss close to zero."""
    import torch

    from networks.idispnet import IDispNet, IDispNetConfig, masked_smooth_l1

    torch.manual_seed(0)
    cfg = IDispNetConfig.tiny()
    net = IDispNet.from_config(cfg)
    b, h, w = 8, 32, 32
    left = torch.rand(b, 3, h, w)
    d = torch.randint(-4, 5, (b,))
    # right(x) = left(x + d): the left pixel x matches the right pixel x - d
    right = torch.stack([torch.roll(left[i], shifts=-int(d[i]), dims=-1) for i in range(b)])
    target = d.float()[:, None, None].expand(b, h, w).clone()
    mask = torch.zeros(b, h, w, dtype=torch.bool)
    mask[:, 8:24, 8:24] = True  # away from the wrapped-around columns
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(80):
        loss = masked_smooth_l1(net(left, right), target, mask, cfg.loss_weights)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[0] > 1.0 and min(losses[-10:]) < 0.02 * losses[0] and min(losses[-10:]) < 0.05


def test_the_step_benchmark_times_both_formulations_and_restores_the_module(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from types import SimpleNamespace

    from disprcnn.bench import idisp_step

    calls = []

    def counted(volume, size):
        calls.append(size)
        return trilinear_upsample(volume, size)

    monkeypatch.setattr(idispnet, "trilinear_upsample", counted)
    layout = idispnet.AGGREGATION_MEMORY_FORMAT
    tiny_config = IDispNetConfig.tiny()
    config = SimpleNamespace(config={"idispnet": tiny_config, "train_idisp": SimpleNamespace(batch_size=2)})
    result = idisp_step(config, steps=1, rounds=1, threads=1)
    assert set(result["step_seconds"]) == {"as_built", "reference"} and min(result["step_seconds"].values()) > 0
    assert result["first_step_max_disparity_difference_px"] < 1e-2  # the same network, two formulations
    # only the as-built run's 2 forward passes (a warm-up and one timed step) reached our upsampling
    assert len(calls) == 2 * tiny_config.hourglasses
    assert idispnet.trilinear_upsample is counted and idispnet.AGGREGATION_MEMORY_FORMAT is layout
