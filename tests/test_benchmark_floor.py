"""Issue 16: the refresh floor's second measure, the refresh's GEMVs replayed alone (no timing asserted)."""

import sys
from pathlib import Path

import pytest
import torch
from lift_test_utils import force_reading_policy

from lerobot_lift.keys import OBS_WRENCH
from lerobot_lift.policy import packed
from lerobot_lift.policy.tiny import random_batch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from reactive_latency import gemv_replay


@pytest.mark.parametrize("packing", [False, True])
def test_gemv_replay_calls_every_gemv_of_a_refresh_again_in_order(monkeypatch, packing):
    if packing:  # float32 packing stands in for bf16 oneDNN (as in test_compiled_refresh)
        monkeypatch.setattr(packed, "available", lambda: True)
        monkeypatch.setattr(
            packed, "eligible", lambda m: type(m) is torch.nn.Linear and m.weight.device.type == "cpu"
        )
    policy = force_reading_policy()
    batch = random_batch(policy.config, batch_size=2, generator=torch.Generator().manual_seed(3))
    batch[OBS_WRENCH] = batch[OBS_WRENCH][:, 0]  # a control step's newest frame
    runtime = policy.runtime
    seen: list[torch.nn.Module] = []

    def counting(cls):  # an independent count: each class's own forward, not a module hook
        forward = cls.forward

        def wrapped(self, x):
            seen.append(self)
            return forward(self, x)

        monkeypatch.setattr(cls, "forward", wrapped)

    for cls in (torch.nn.Linear, packed.PackedLinear, packed.PackedConcat):
        counting(cls)
    with torch.no_grad():
        policy.select_action(batch)
        seen.clear()
        replay, calls = gemv_replay(lambda: runtime._refresh(None, 4))
        during_refresh, actions = list(seen), runtime.state.actions.clone()
        seen.clear()
        replay()
    # Every layer at each denoising step, plus the force memory's keys/values.
    assert calls == len(during_refresh) > policy.config.num_inference_steps
    assert [id(m) for m in seen] == [id(m) for m in during_refresh]
    fused = sum(isinstance(m, packed.PackedConcat) for m in during_refresh)
    assert (fused > 0) == packing  # packed: q/k/v and gate/up run as one GEMV each, and are replayed
    assert torch.equal(runtime.state.actions, actions)  # the replay leaves the chunk alone


def test_floor_gemv_kernels_agree_and_count_their_weight_bytes():
    from reactive_latency import gemv_kernels

    kernels, nbytes = gemv_kernels("cpu", mib=1)
    side = int((2**20 / 2) ** 0.5)
    assert nbytes == side * side * 2  # a bf16 side x side weight, the bytes the bandwidth divides
    outs = {name: kernel() for name, kernel in kernels.items()}
    assert "plain" in outs and all(out.shape == (1, side) for out in outs.values())
    if "packed" in outs:  # oneDNN's packed layout computes the same product
        torch.testing.assert_close(outs["packed"].float(), outs["plain"].float(), atol=2e-2, rtol=2e-2)


def _hand_kernel(build_directory: Path):
    from gemv_kernels import build_hand_kernel

    # A fresh build directory: a lock left in torch's cache by a killed build would hang the test.
    hand, why = build_hand_kernel(str(build_directory))
    if hand is None:
        pytest.skip(why)
    return hand


@pytest.mark.slow
def test_hand_written_gemv_matches_a_float64_product_and_refuses_bad_shapes(tmp_path):
    hand = _hand_kernel(tmp_path)  # built by torch's extension loader: tens of seconds
    g = torch.Generator().manual_seed(0)
    for n, k in ((8, 32), (2560, 1024), (1024, 4096)):
        w = torch.randn(n, k, generator=g).bfloat16()
        x = torch.randn(1, k, generator=g).bfloat16()
        want = (x.double() @ w.double().T).bfloat16()  # independent: float64 on the same bf16 inputs
        other = torch.randn(3, 64).bfloat16()  # a next weight of another size: only prefetched
        for nxt, ahead in ((w, 0), (w, 4096), (other, 1 << 20)):  # prefetching changes no result
            got = hand.gemv(w, x, nxt, ahead)
            assert got.shape == (1, n) and got.dtype == torch.bfloat16
            # Each side rounded once to bf16 (the float32 sum's own error is far smaller): at most one bf16
            # ulp apart, <= 2**-7 relative; absolute where the sum cancels.
            torch.testing.assert_close(got.float(), want.float(), atol=1e-2, rtol=2**-7)
    w = torch.zeros(6, 32).bfloat16()
    with pytest.raises(RuntimeError, match=r"out % 4 == 0.*weight \(6, 32\)"):
        hand.gemv(w, torch.zeros(1, 32).bfloat16(), w, 0)
    with pytest.raises(RuntimeError, match=r"in % 32 == 0.*weight \(8, 48\)"):
        hand.gemv(torch.zeros(8, 48).bfloat16(), torch.zeros(1, 48).bfloat16(), w, 0)
    with pytest.raises(RuntimeError, match=r"x of shape \(1, in\).*x \[2, 16\]"):
        hand.gemv(torch.zeros(8, 32).bfloat16(), torch.zeros(2, 16).bfloat16(), w, 0)
    with pytest.raises(RuntimeError, match="must be bfloat16"):
        hand.gemv(w.float(), torch.zeros(1, 32), w, 0)
