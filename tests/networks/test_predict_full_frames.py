"""Full frames two a pass (predict-fullframe): a frame's disparity is the same bytes whichever
frames share its forward pass (and however the runner chunks the split), and within float
rounding of a pass of its own."""
from __future__ import annotations

import torch

from networks.configs import IDispNetConfig
from networks.idispnet import IDispNet
from networks.tasks import predict_full_frame, predict_full_frames


def _frames(sizes: list[tuple[int, int]], seed: int = 0) -> list[tuple[torch.Tensor, torch.Tensor]]:
    g = torch.Generator().manual_seed(seed)
    return [((torch.rand(1, 3, h, w, generator=g) * 255).to(torch.uint8),
             (torch.rand(1, 3, h, w, generator=g) * 255).to(torch.uint8)) for h, w in sizes]


def _model() -> IDispNet:
    torch.manual_seed(0)
    config = IDispNetConfig(base_channels=4, feature_blocks=(1, 1, 1, 1), spp_levels=(1, 2), hourglasses=2,
                            min_disp=0, max_disp=16, loss_weights=(0.5, 1.0), roi_size=32)
    return IDispNet.from_config(config).eval()


def test_a_frame_gets_the_same_bytes_whatever_shares_its_pass() -> None:
    model = _model()
    frames = _frames([(30, 45), (30, 45), (20, 40), (30, 45)])  # two sizes, an odd count of one
    with torch.no_grad():
        together = predict_full_frames(model, frames, 2, "cpu")
        alone = [predict_full_frames(model, [f], 2, "cpu")[0] for f in frames]
        single = [predict_full_frame(model, left, right, "cpu")[0] for left, right in frames]
    for k, frame in enumerate(frames):
        assert together[k].shape == frame[0].shape[-2:]
        assert torch.equal(together[k], alone[k])  # neighbours and chunking change nothing
        torch.testing.assert_close(together[k], single[k], rtol=0, atol=1e-4)  # batch 1: rounding only
    # frames 0 and 1 differ, so their equal bytes above are not one frame's copy
    assert not torch.equal(together[0], together[1])
