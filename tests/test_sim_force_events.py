"""Force decides: per task, two worlds whose wrist images look alike at the expert's contact decision, one in
contact and one not, told apart by the wrench."""

import pytest

from lerobot_lift.sim.experts.book import BOTTOM_FORCE
from lerobot_lift.sim.force_events import ForcePair, plot, record_pair

# task -> least difference of the two worlds' observed force at the decision (N); the book's is the push-back
# at which its expert releases (it lowers at 2 mm a step near the board, so the decision comes at about 5 N).
EVENTS = {"towel_fold": 1.5, "book_insertion": BOTTOM_FORCE, "hanoi_ring": 1.5}


@pytest.fixture(scope="module")
def pairs() -> dict[str, ForcePair]:
    return {task: record_pair(task, seed=0) for task in EVENTS}


@pytest.mark.parametrize("task", list(EVENTS))
def test_force_tells_apart_what_the_wrist_image_does_not(task, pairs):
    pair = pairs[task]
    k = pair.step
    # World A is in contact at the decision, world B is not (privileged contact force).
    assert pair.touching.contact[k] > 1.0 and pair.free.contact[k] < 0.1
    assert pair.force_difference() >= EVENTS[task]
    # ...while the two images differ about as much as one step of the approach changes one image.
    assert pair.image_difference() <= max(2.5 * pair.typical_step_change(), 0.02)


def test_the_pair_is_plotted(pairs, tmp_path):
    path = plot(pairs["book_insertion"], tmp_path / "pair.png")
    assert path.is_file() and path.stat().st_size > 10_000
