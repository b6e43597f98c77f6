"""docs/sim.md's numbers are the code's: each fact below is written from the constant it describes and must
appear in the docs word for word, so changing a range, a limit or an offset without the docs fails here."""

from pathlib import Path

import numpy as np
import pytest

from lerobot_lift.sim import necessity, red_team
from lerobot_lift.sim.registration import MAX_EPISODE_STEPS
from lerobot_lift.sim.robot import TRANS_KP
from lerobot_lift.sim.tasks import book, hanoi, towel

SIM_MD = " ".join(
    (Path(__file__).resolve().parents[1] / "docs" / "sim.md").read_text().split()
)  # line breaks as spaces


def cm(x: float) -> str:
    return f"{100 * x:g}"


def mm(x: float) -> str:
    return f"{1000 * x:g}"


def deg(rad: float) -> str:
    return f"{np.rad2deg(rad):.0f}"


FACTS = {
    "book board height": f"board top {cm(book.FLOOR_Z[0])}-{cm(book.FLOOR_Z[1])} cm above the table",
    "book shelf front": f"shelf front at x = {book.FRONT_X[0]:g}-{book.FRONT_X[1]:g} m",
    "book slot y": f"y = ±{cm(book.SLOT_Y[1])} cm",
    "book depth": f"slot depth (front to the stop) {cm(book.DEPTH[0])}-{cm(book.DEPTH[1])} cm",
    "book neighbours": f"each neighbour {cm(book.NEIGHBOUR_HEIGHT[0])}-{cm(book.NEIGHBOUR_HEIGHT[1])} cm tall, its "
    f"spine ±{cm(book.NEIGHBOUR_SPINE)} cm",
    "book grip": f"the fingertips {cm(book.GRIP_DEPTH[0])}-{cm(book.GRIP_DEPTH[1])} cm below",
    "book start height": f"the book bottom {cm(book.START_ABOVE[0])}-{cm(book.START_ABOVE[1])} cm above the tallest",
    "book start lateral": f"±{mm(book.START_LATERAL)} mm off the slot axis (within the "
    f"{mm(book.SLOT_HALF_WIDTH - book.BOOK_HALF[1])} mm clearance",
    "book protrusion": f"protruding {cm(book.START_PROTRUSION[0])}-{cm(book.START_PROTRUSION[1])} cm",
    "book start yaw": f"yaw ±{book.START_YAW:g} rad",
    "book joint friction": f"({book.JOINT_FRICTION_STD:g} N std per axis, {book.JOINT_FRICTION_TAU:g} s correlation",
    "book joint friction, necessity": f"(`JOINT_FRICTION_STD` = {book.JOINT_FRICTION_STD:g} N per axis",
    "book home": f"within {mm(book.HOME_TOL)} mm) and the push has let off (below {book.LET_OFF:g} N for "
    f"{book.HOME_STEPS} steps",
    "book side collision": f"more than {book.SIDE_FORCE_FAIL:g} N, or more than {book.SIDE_FORCE_TOUCH:g} N for "
    f"{book.SIDE_PERSIST} steps",
    "book crush": f"pushing on with more than {book.CRUSH_FORCE:g} N for {book.CRUSH_STEPS} steps",
    "book drop": f"more than {mm(book.DROP_HEIGHT)} mm above the board at the last held step",
    "book fell": f"`book_fell` (tilted past {deg(book.FELL_TILT)}°)",
    "hanoi pole": f"the pole at ({hanoi.NOMINAL_POLE_XY[0]:.2f}, {hanoi.NOMINAL_POLE_XY[1]:g}) ± "
    f"{cm(hanoi.POLE_XY)} cm per axis; {cm(hanoi.POLE_HEIGHT[0])}-{cm(hanoi.POLE_HEIGHT[1])} cm tall",
    "hanoi pedestal": f"{cm(hanoi.PEDESTAL[0])}-{cm(hanoi.PEDESTAL[1])} cm pedestal",
    "hanoi ring": f"ring ±{mm(hanoi.RING_OFFSET)} mm off the TCP",
    "hanoi start": f"{cm(hanoi.START_HEIGHT[0])}-{cm(hanoi.START_HEIGHT[1])} cm above the pole top, the pole axis "
    f"within {cm(hanoi.START_OFFSET)} cm",
    "hanoi start tilt": f"roll/pitch ±{hanoi.START_TILT:g} rad, yaw ±{hanoi.START_YAW:g} rad",
    "towel table": f"table top at {cm(towel.TABLE_Z[0])}-{cm(towel.TABLE_Z[1])} cm",
    "towel shift": f"shifted ±{cm(towel.START_SHIFT)} cm in x and y and rotated ±{deg(towel.START_YAW)}°",
    "towel start": f"starts {cm(towel.START_ABOVE[0])}-{cm(towel.START_ABOVE[1])} cm directly above",
    "towel fold": f"within {cm(towel.FOLD_TOL)} cm of their targets (and below {cm(towel.FOLD_HEIGHT)} cm)",
    "episode limit": f"**2 minutes = {MAX_EPISODE_STEPS} steps**",
    "servo": f"{TRANS_KP:g} N/m",
    "necessity seeds": f"seeds {necessity.FIRST_SEED}-{necessity.FIRST_SEED + 29}",
    "red team demo seeds": f"({red_team.DEMO_SEEDS.start}-{red_team.DEMO_SEEDS.stop - 1})",
    "red team bound": f"succeeds in <= {necessity.RED_TEAM_MAX:.0%}",
}


@pytest.mark.parametrize("fact", list(FACTS))
def test_sim_docs_state_the_codes_value(fact):
    assert FACTS[fact] in SIM_MD, f"docs/sim.md should say: {FACTS[fact]!r}"
