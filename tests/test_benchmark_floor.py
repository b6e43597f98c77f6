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
