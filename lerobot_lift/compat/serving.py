"""LeRobot's policy server (``lerobot-policy-server``) for a policy that refreshes its action every control tick.

LeRobot 0.7's server answers each request with ``predict_action_chunk``'s chunk (``PolicyRunner.predict`` ->
``predict_chunk``) and batches exactly the features it serves. A reactive LIFT policy computes each action
from the newest wrench inside ``select_action``, against a prefix cached per chunk, and a robot reports its
wrench inside ``observation.state``. Two hooks that LeRobot would call natively, where a policy defines them:

- ``policy.serves_steps`` (bool) with ``policy.serve_step(batch) -> (B, H, A)``: each request is one step of
  the policy's own action loop (``execution_steps = 1`` in its ``chunk_inference_spec``), the session
  keeping its state: installed over ``lerobot.inference.policy_runner.predict_chunk``;
- ``policy.served_batch(batch) -> batch``: a request's batch in the policy's layout, before the
  preprocessor: installed over ``PolicyRunner._batch``.

A policy without them is served exactly as LeRobot serves it. Upstream, an ``ExecutionMode.STEP`` in which the
runner calls ``select_action``, and a policy hook on the runner's batch, would replace both (docs/inference.md).
``tests/test_compat.py`` checks both targets.
"""

from __future__ import annotations

from typing import Any

_MARK = "__lift_serving__"


class _StepAsChunk:
    """A step-serving policy as ``predict_chunk`` calls it: each "chunk" is one refreshed action."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def predict_action_chunk(self, batch: dict[str, Any], **_: Any) -> Any:
        return self.policy.serve_step(batch)


def install() -> None:
    """Wrap the two targets (idempotent); LIFT's policy calls this when it is built."""
    from lerobot.inference import policy_runner

    original = policy_runner.predict_chunk
    if not getattr(original, _MARK, False):

        def predict_chunk(policy: Any, postprocessor: Any, prepared: Any, **kwargs: Any) -> Any:
            if getattr(policy, "serves_steps", False):
                policy = _StepAsChunk(policy)
            return original(policy, postprocessor, prepared, **kwargs)

        setattr(predict_chunk, _MARK, True)
        predict_chunk.__wrapped__ = original  # type: ignore[attr-defined]
        policy_runner.predict_chunk = predict_chunk

    runner = policy_runner.PolicyRunner
    batch = runner._batch
    if not getattr(batch, _MARK, False):

        def _batch(self: Any, observation: Any) -> dict[str, Any]:
            out = batch(self, observation)
            adapt = getattr(self.policy, "served_batch", None)
            return adapt(out) if callable(adapt) else out

        setattr(_batch, _MARK, True)
        _batch.__wrapped__ = batch  # type: ignore[attr-defined]
        runner._batch = _batch
