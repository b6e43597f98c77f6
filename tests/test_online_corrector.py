"""Issue 6: the scripted corrector's triggers and hand-back, against a stub expert with a known plan."""

import numpy as np

from lerobot_lift.online.corrector import CorrectorConfig, ScriptedCorrector


class PlanExpert:
    """Plans `plan`; deviation is the plain distance (the sim experts weight the gripper by 0.5)."""

    def __init__(self, plan):
        self.plan = np.asarray(plan, np.float32)

    def reset(self):
        pass

    def act(self, env):
        return self.plan.copy()

    def deviation(self, env, action):
        return float(np.linalg.norm(self.plan - np.asarray(action)))


def _obs(pos=(0.0, 0.0, 0.0), force=0.0):
    return {
        "agent_pos": np.array([*pos, 0, 0, 0, 1], np.float32),
        "wrench": np.array([0, 0, force, 0, 0, 0], np.float32),
    }


PLAN = [0.5, 0, 0, 0, 0, 0, 1.0]


def test_no_trigger_while_the_policy_follows_the_plan_and_progresses():
    c = ScriptedCorrector(PlanExpert(PLAN), CorrectorConfig(stall_steps=5), safety_threshold=40.0)
    for t in range(20):
        d = c.step(None, _obs(pos=(0.01 * t, 0, 0)), np.array(PLAN), {"score": 0.0})
        assert not d.take_over


def test_deviation_needs_consecutive_steps_unless_critical():
    c = ScriptedCorrector(
        PlanExpert(PLAN), CorrectorConfig(deviation_tol=0.6, deviation_steps=3, critical_tol=0.9)
    )
    off = np.array([-0.2, 0, 0, 0, 0, 0, 1.0])  # 0.7 from the plan
    moving = [_obs(pos=(0.01 * t, 0, 0)) for t in range(4)]
    assert [c.step(None, moving[t], off, {}).take_over for t in range(3)] == [False, False, True]
    c.reset()
    far = np.array([-0.5, 0, 0, 0, 0, 0, 1.0])  # 1.0 from the plan: at once
    d = c.step(None, _obs(), far, {})
    assert d.take_over and d.trigger == "deviation" and np.allclose(d.action, PLAN)


def test_gripper_flip_and_safety_wrench_take_over_at_once():
    c = ScriptedCorrector(
        PlanExpert(PLAN), CorrectorConfig(gripper_tol=0.6, safety_fraction=0.7), safety_threshold=40.0
    )
    assert c.step(None, _obs(), np.array([0.5, 0, 0, 0, 0, 0, 0.2]), {}).trigger == "gripper"
    c.reset()
    assert c.step(None, _obs(force=29.0), np.array(PLAN), {}).trigger == "safety_wrench"  # > 0.7 * 40 N


def test_stall_is_no_progress_and_no_motion():
    c = ScriptedCorrector(PlanExpert(PLAN), CorrectorConfig(stall_steps=5, stall_motion=0.004))
    decisions = [
        c.step(None, _obs(pos=(0.001 * (t % 2), 0, 0)), np.array(PLAN), {"score": 0.25}) for t in range(7)
    ]
    assert [d.take_over for d in decisions][:5] == [False] * 5 and decisions[5].trigger == "stall"


def test_hand_back_after_the_minimum_hold_once_the_policy_agrees():
    cfg = CorrectorConfig(min_takeover_steps=3, max_takeover_steps=50, handback_tol=0.3, critical_tol=0.9)
    c = ScriptedCorrector(PlanExpert(PLAN), cfg)
    far = np.array([-0.5, 0, 0, 0, 0, 0, 1.0])
    assert c.step(None, _obs(), far, {}).take_over
    held = [c.step(None, _obs(), np.array(PLAN), {}).take_over for _ in range(4)]
    assert held == [True, True, False, False]  # held for 3 steps, then handed back to an agreeing policy


def test_pushing_into_a_resisting_contact_takes_over_after_two_steps():
    """The policy commands +x while the wrench pushes back along -x with 8 N: an operator stops that."""
    c = ScriptedCorrector(PlanExpert(PLAN), CorrectorConfig(pushing_force=6.0, pushing_steps=2))
    pushed = {"agent_pos": np.zeros(7, np.float32), "wrench": np.array([-8.0, 0, 0, 0, 0, 0], np.float32)}
    into = np.array(PLAN)  # +x, into the contact
    assert not c.step(None, pushed, into, {}).take_over
    d = c.step(None, pushed, into, {})
    assert d.take_over and d.trigger == "pushing"
    # The same force while moving away from it, or holding still, is not pushing into it.
    c.reset()
    away = np.array([-0.5, 0, 0, 0, 0, 0, 1.0])
    expert_away = ScriptedCorrector(PlanExpert(away), CorrectorConfig(pushing_force=6.0, pushing_steps=2))
    still = np.array([0, 0, 0, 0, 0, 0, 1.0])
    expert_still = ScriptedCorrector(PlanExpert(still), CorrectorConfig(pushing_force=6.0, pushing_steps=2))
    assert not any(expert_away.step(None, pushed, away, {}).take_over for _ in range(4))
    assert not any(expert_still.step(None, pushed, still, {}).take_over for _ in range(4))


def test_a_threshold_can_turn_its_trigger_off_but_a_count_cannot_be_zero():
    off = CorrectorConfig(
        stall_motion=0.0, handback_tol=0.0, deviation_tol=float("inf"), pushing_force=float("inf")
    )
    assert off.stall_motion == 0.0 and off.deviation_tol == float("inf")
    for bad, message in (
        ({"stall_steps": 0}, "corrector.stall_steps must be a positive int, got 0"),
        ({"deviation_tol": float("nan")}, "corrector.deviation_tol must be a number > 0"),
        ({"gripper_tol": 0.0}, "corrector.gripper_tol must be a number > 0"),
        ({"min_takeover_steps": 61}, "corrector.min_takeover_steps (61) must be <= max_takeover_steps (60)"),
    ):
        try:
            CorrectorConfig(**bad)
        except ValueError as e:
            assert message in str(e)
        else:
            raise AssertionError(f"{bad} was accepted")
