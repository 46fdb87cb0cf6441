"""``aerosol:`` in testbeds and protocols, and aerosol files a lab writes itself."""

from __future__ import annotations

import pytest

from aerosafe_daq.errors import ProtocolError
from aerosafe_daq.protocol import load_protocol, load_testbed
from aerosafe_daq.sim.aerosol import AerosolError, load_aerosol
from aerosafe_daq.sim.world import World
from tests.conftest import PROTOCOLS

QUICKSTART = (PROTOCOLS / "quickstart.yaml").read_text()


def protocol_with(tmp_path, line: str):
    text = QUICKSTART.replace("seed: 1\n", f"seed: 1\n{line}\n")
    text = text.replace("testbed: testbeds/", f"testbed: {PROTOCOLS}/testbeds/")
    text = text.replace("devices: devices/", f"devices: {PROTOCOLS}/devices/")
    path = tmp_path / "p.yaml"
    path.write_text(text)
    return path


def test_a_protocol_s_aerosol_reaches_the_twin_of_its_runs(tmp_path):
    plan = load_protocol(protocol_with(tmp_path, "aerosol: respiratory"))
    assert plan.testbed.aerosol == "respiratory"
    assert World.for_testbed(plan.testbed, resolution_m=0.5).aerosol.name == "respiratory"
    assert load_protocol(PROTOCOLS / "quickstart.yaml").testbed.aerosol == "fog"


def test_an_unknown_aerosol_is_a_problem_at_its_line(tmp_path):
    with pytest.raises(ProtocolError) as caught:
        load_protocol(protocol_with(tmp_path, "aerosol: smoke"))
    text = str(caught.value.problems[0])
    assert "unknown aerosol 'smoke'" in text and ":7:" in text


def test_a_lab_can_describe_its_own_aerosol_in_a_file(tmp_path):
    (tmp_path / "haze.yaml").write_text(
        "haze:\n  cmd_um: 0.5\n  gsd: 1.5\n  density_g_cm3: 1.0\n"
        "  deposition_per_h: [0.1, 0.2, 0.5, 1, 2]\n  volatile_fraction: 0.5\n")
    bed_text = (PROTOCOLS / "testbeds" / "chamber-3x3.yaml").read_text()
    (tmp_path / "bed.yaml").write_text(bed_text + "\naerosol: haze.yaml\n")
    bed = load_testbed(tmp_path / "bed.yaml")
    haze = World.for_testbed(bed, resolution_m=0.5).aerosol
    assert haze.name == "haze" and haze.volatile_fraction == 0.5
    (tmp_path / "bad.yaml").write_text("haze:\n  cmd_um: 0.5\n  gsd: 1.5\n")
    with pytest.raises(AerosolError, match="missing key 'density_g_cm3'"):
        load_aerosol(tmp_path / "bad.yaml")
    (tmp_path / "typo.yaml").write_text("haze: {cmd_um: 0.5, gsd: 1.5, density: 1}\n")
    with pytest.raises(AerosolError, match="unknown key 'density'"):
        load_aerosol(tmp_path / "typo.yaml")
