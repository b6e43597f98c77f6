"""Force decides: at each task's key event the wrist image barely changes while the wrench jumps."""

import numpy as np
import pytest

from lerobot_lift.sim.force_events import EventTrace, plot, record

# task -> (least |change of fz| over the event, in N)
EVENTS = {"towel_fold": 1.5, "book_insertion": 5.0, "hanoi_ring": 3.0}


@pytest.fixture(scope="module")
def traces() -> dict[str, EventTrace]:
    return {task: record(task, seed=0) for task in EVENTS}


@pytest.mark.parametrize("task", list(EVENTS))
def test_force_resolves_what_the_wrist_image_does_not(task, traces):
    trace = traces[task]
    k, d = trace.event_step, trace.decision_step
    assert k > 1, "the privileged contact of the event never happened"
    # The expert acts on the force within two control steps of the contact, not before it.
    assert k <= d <= k + 2
    fz = np.array(trace.force)[:, 2]
    assert abs(fz[d] - fz[k - 1]) >= EVENTS[task]
    # ...while the wrist image changes no more than on a typical approach step.
    change = np.abs(trace.images[d].astype(float) - trace.images[k - 1].astype(float)).mean() / 255.0
    typical = np.median([trace.image_change(s) for s in range(max(1, k - 10), k)])
    assert change <= max(2.0 * typical, 0.02)
    assert trace.score > 0.0


def test_the_event_trace_is_plotted(traces, tmp_path):
    path = plot(traces["book_insertion"], tmp_path / "trace.png")
    assert path.is_file() and path.stat().st_size > 10_000
