"""How far a rover drives between two cells: the shortest 4-neighbour path around furniture.

Expected lengths are counted by hand on the grid: a step along a row (to the next column)
is one cell width, a step along a column (to the next row) one cell depth. In the shipped
3 m x 3 m chamber both are 1 m; its ``furnished`` layout blocks [1, 0] (a cardboard box) and
[1, 2] (a file cabinet), so going up either side wall means going round through [1, 1].
"""

from __future__ import annotations

import pytest

from aerosafe_daq.protocol import load_testbed
from tests.conftest import PROTOCOLS

CHAMBER = PROTOCOLS / "testbeds" / "chamber-3x3.yaml"


@pytest.fixture(scope="module")
def chamber():
    return load_testbed(CHAMBER)


@pytest.mark.parametrize(("start", "goal", "metres"), [
    ((1, 1), (1, 1), 0.0), ((0, 0), (0, 2), 2.0), ((0, 0), (2, 2), 4.0), ((2, 0), (0, 0), 2.0),
])
def test_paths_in_the_open_chamber(chamber, start, goal, metres):
    assert chamber.path_length_m(start, goal) == pytest.approx(metres)


@pytest.mark.parametrize(("start", "goal", "metres"), [
    ((0, 0), (2, 0), 4.0),  # round the box: (0,1), (1,1), (2,1), then (2,0)
    ((0, 2), (2, 2), 4.0),  # round the cabinet
    ((0, 1), (2, 1), 2.0),  # straight up the middle
])
def test_paths_around_the_furniture(chamber, start, goal, metres):
    assert chamber.path_length_m(start, goal, "furnished") == pytest.approx(metres)


def test_a_row_step_and_a_column_step_cost_their_own_cell_size(lab):
    text = CHAMBER.read_text().replace("size_m: [3.0, 3.0, 2.4]", "size_m: [3.0, 6.0, 2.4]")
    long_room = load_testbed(lab.write("testbeds/long.yaml", text))
    assert long_room.cell_size_m == pytest.approx((1.0, 2.0))
    assert long_room.path_length_m((0, 0), (2, 0)) == pytest.approx(4.0)  # two 2 m rows
    assert long_room.path_length_m((0, 0), (0, 2)) == pytest.approx(2.0)  # two 1 m columns
    assert long_room.path_length_m((0, 0), (2, 2)) == pytest.approx(6.0)


def test_a_cell_that_cannot_be_reached_has_no_path(lab):
    text = CHAMBER.read_text().replace("accessible: all", "accessible: [[0, 0], [0, 2], [2, 2]]")
    walled = load_testbed(lab.write("testbeds/walled.yaml", text))
    assert walled.path_length_m((0, 0), (2, 2)) is None
