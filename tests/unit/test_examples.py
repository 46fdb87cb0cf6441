"""Shipped examples found by name, copied by ``aerosafe init``; provenance; the light install's
one-line errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from aerosafe_daq import examples, provenance
from aerosafe_daq.errors import MissingExtraError, ProtocolError
from aerosafe_daq.extras import missing_extra
from aerosafe_daq.protocol import load_profile, load_protocol, load_testbed

REPO = Path(__file__).resolve().parents[2]
LIGHT = REPO / "tests" / "light_node.py"


def test_a_name_finds_the_shipped_file_and_a_path_that_exists_wins(tmp_path, monkeypatch):
    assert examples.resolve("protocol", "quickstart") == \
        examples.root() / "protocols" / "quickstart.yaml"
    assert load_testbed("chamber-3x3").name == "chamber-3x3"
    assert load_profile("sim").name == "sim"
    assert len(load_protocol("quickstart").trials) == 3
    monkeypatch.chdir(tmp_path)
    (tmp_path / "quickstart").write_text("name: mine\n")  # a file of that name here
    assert examples.resolve("protocol", "quickstart") == Path("quickstart")
    assert examples.resolve("protocol", "./elsewhere.yaml") == Path("./elsewhere.yaml")


def test_an_unknown_name_lists_what_ships(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ProtocolError) as err:
        load_protocol("quikstart")
    assert str(err.value).startswith("quikstart:1:1: no such file, and no shipped protocol")
    assert "quickstart" in str(err.value) and "grid-sweep" in str(err.value)


def test_a_lab_protocol_may_name_the_shipped_testbed_and_profile(tmp_path):
    shipped = (examples.root() / "protocols" / "quickstart.yaml").read_text()
    mine = shipped.replace("testbed: testbeds/chamber-3x3.yaml", "testbed: chamber-3x3") \
        .replace("devices: devices/sim.yaml", "devices: sim")
    assert mine != shipped
    (tmp_path / "mine.yaml").write_text(mine)
    assert load_protocol(tmp_path / "mine.yaml").testbed.name == "chamber-3x3"


def test_init_copies_every_shipped_yaml_keeping_the_layout_and_the_users_edits(tmp_path):
    shipped = sorted(p.relative_to(examples.root()) for p in
                     (examples.root() / "protocols").rglob("*.yaml"))
    written = examples.copy_examples(tmp_path / "lab")
    assert sorted(p.relative_to(tmp_path / "lab") for p in written) == shipped
    edited = tmp_path / "lab" / "protocols" / "quickstart.yaml"
    edited.write_text(edited.read_text().replace("name: quickstart", "name: ours"))
    assert examples.copy_examples(tmp_path / "lab") == []  # nothing overwritten
    assert "name: ours" in edited.read_text()
    assert load_protocol(edited).name == "ours"  # the copies' relative references hold
    assert len(examples.copy_examples(tmp_path / "lab", force=True)) == len(shipped)


def test_the_version_and_source_say_which_commit_made_the_data():
    source = provenance.source()
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True,
                          text=True)
    if head.returncode == 0 and (REPO / ".git").exists():  # a checkout: from git, dirty a bool
        assert source["commit"] == head.stdout.strip()
        assert isinstance(source["dirty"], bool)
    elif head.returncode == 0 and source["commit"]:  # a copy of one: from the version's +g
        assert head.stdout.strip().startswith(source["commit"])
    software = provenance.software()
    for dist in ("scipy", "numpy", "torch", "onnxruntime", "pyroomacoustics", "mcap"):
        assert dist in software  # a version, or None when not installed
    assert software["aerosafe-daq"] == provenance.version()


@pytest.mark.parametrize(("version", "commit", "dirty"), [
    ("0.1.dev42+g1fa87a8", "1fa87a8", False),
    ("0.1.1.dev3+g1fa87a8c5.d20261222", "1fa87a8c5", True),
    ("0.0.1.dev152+unknown.g1fa87a8c5.d20261222", "1fa87a8c5", True),
    ("0.1.0", None, None),
])
def test_a_wheel_s_version_gives_its_commit_and_dirty_flag(monkeypatch, version, commit, dirty):
    """Outside a checkout the commit comes from setuptools-scm's local version."""
    monkeypatch.setattr(provenance, "version", lambda: version)
    monkeypatch.setattr(provenance, "_git_checkout", lambda: None)
    provenance.source.cache_clear()
    try:
        assert provenance.source() == {"version": version, "commit": commit, "dirty": dirty}
    finally:
        provenance.source.cache_clear()


def test_a_missing_optional_library_is_named_with_its_extra():
    error = missing_extra(ModuleNotFoundError("No module named 'pandas'", name="pandas"))
    assert isinstance(error, MissingExtraError)
    assert str(error) == "this needs pandas, part of the lab extra: pip install 'aerosafe-daq[lab]'"
    assert "scikit-learn" in str(missing_extra(ImportError("x", name="sklearn.svm")))
    assert missing_extra(ImportError("x", name="aerosafe_daq.nothing")) is None  # a real bug


def _light(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(LIGHT), *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120)


def test_the_node_install_validates_profiles_and_a_workstation_command_names_its_extra(tmp_path):
    """Without pandas, pyarrow, scipy or torch (the node install): the CLI starts, checks a
    node's profile, and ``run`` says in one line what to install."""
    profile = tmp_path / "pi.yaml"
    profile.write_text("name: pi\nsensors:\n  pm-01: {driver: sps30-uart, port: /dev/ttyUSB0}\n"
                       "cougher:\n  fog: {driver: relay-lcus, port: /dev/ttyUSB1, channel: 1}\n")
    checked = _light("validate", str(profile), "chamber-3x3", cwd=tmp_path)
    assert checked.returncode == 0, checked.stderr
    assert "ok" in checked.stdout and "device profile pi" in checked.stdout
    assert _light("node", "--help", cwd=tmp_path).returncode == 0
    ran = _light("run", "quickstart", "--out", "qs", cwd=tmp_path)
    assert ran.returncode == 2
    assert ran.stderr.strip().splitlines() == [
        "error: this needs " + ran.stderr.split("this needs ")[1].split(",")[0]
        + ", part of the lab extra: pip install 'aerosafe-daq[lab]'"]
    assert "Traceback" not in ran.stderr
    assert not (tmp_path / "qs").exists()  # refused before anything was written
