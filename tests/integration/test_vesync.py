"""The real ``vesync`` purifier driver, on pyvesync, against the local VeSync cloud over HTTP."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("pyvesync")

from pyvesync import const  # noqa: E402

from aerosafe_daq.devices.base import (  # noqa: E402
    DeviceError,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    Purifier,
    PurifierStatus,
)
from aerosafe_daq.devices.registry import DeviceContext, open_device  # noqa: E402
from aerosafe_daq.devices.vesync import PurifierSettingError, VesyncPurifier  # noqa: E402
from aerosafe_daq.protocol.profile import VesyncPurifier as VesyncSettings  # noqa: E402
from aerosafe_daq.sim.emulators.vesync_cloud import (  # noqa: E402
    VesyncCloud,
    pyvesync_pointed_at,
)

EMAIL = "lab.operator@example.org"
PASSWORD = "fake-password-for-the-local-emulator"
ENV = {"VESYNC_EMAIL": EMAIL, "VESYNC_PASSWORD": PASSWORD}
ROLE = "purifier.fan"


@pytest.fixture(autouse=True)
def no_threads_left():
    before = set(threading.enumerate())
    yield
    left = [t.name for t in threading.enumerate() if t not in before and t.is_alive()]
    assert not left, f"threads still running: {left}"


@pytest.fixture
def cloud():
    with VesyncCloud() as server:
        server.add_account(EMAIL, PASSWORD)
        yield server


@pytest.fixture
def core(cloud):
    return cloud.add_purifier(EMAIL, name="Lab purifier")


def make_driver(cloud, *, environ=None, base_url: str | None = "cloud", **options):
    """The driver with fast backoff; profile settings among ``options`` go to the settings."""
    names = ("timeout", "device_name", "credentials_file", "email_env", "password_env")
    settings = VesyncSettings(driver="vesync", **{"timeout": "2 s"} | {
        k: options.pop(k) for k in names if k in options})
    context = DeviceContext(environ=ENV if environ is None else environ)
    options.setdefault("backoff_s", 0.02)
    url = cloud.url if base_url == "cloud" else base_url
    return VesyncPurifier(ROLE, settings, context, base_url=url, **options)


def bypass_calls(cloud, method: str):
    return [e for e in cloud.events if e.endpoint == "bypassV2" and e.method == method]


def test_connect_logs_in_and_finds_the_core_200s(cloud, core):
    cloud.add_purifier(EMAIL, name="Hall humidifier", device_type="LUH-A601S-WUSB")
    with make_driver(cloud) as purifier:
        assert isinstance(purifier, Purifier)
        info = purifier.describe()
    assert purifier.describe() == info  # still known after close()
    assert [e.endpoint for e in cloud.events] == ["auth", "login", "devices"]
    assert (info.driver, info.role, info.serial) == ("vesync", ROLE, core.cid)
    assert info.firmware == core.firmware and "Core200S" in info.product
    assert info.detail["uuid"] == core.uuid and info.detail["device_name"] == "Lab purifier"


def test_power_fan_levels_sleep_and_off_reach_the_device_and_status_matches(cloud, core):
    with make_driver(cloud) as purifier:
        purifier.set(True)
        assert cloud.device(core.cid).enabled
        for level in (1, 2, 3):
            purifier.set(True, fan=level)
            seen = cloud.device(core.cid)
            assert (seen.enabled, seen.level, seen.mode) == (True, level, "manual")
            assert purifier.status() == PurifierStatus(True, level, "manual", core.filter_life)
        purifier.set(True, mode="sleep")
        assert cloud.device(core.cid).mode == "sleep"
        assert purifier.status().mode == "sleep" and purifier.status().power
        purifier.set(True, mode="manual")
        assert cloud.device(core.cid).mode == "manual"
        purifier.set(False)
        assert not cloud.device(core.cid).enabled
        assert purifier.status() == PurifierStatus(False, None, "manual", core.filter_life)
    sent = [(e.method, e.data) for e in cloud.commands(core.cid)]
    assert ("setLevel", {"id": 0, "level": 3, "type": "wind"}) in sent
    assert ("setPurifierMode", {"mode": "sleep"}) in sent
    assert sent[-1] == ("setSwitch", {"enabled": False, "id": 0})


@pytest.mark.parametrize("fan, mode, fragment", [
    (4, None, "fan level 4 is not one of core-200s's levels 1, 2, 3"),
    (None, "auto", "mode 'auto' is not one of core-200s's modes"),
    (2, "sleep", "needs manual mode"),
])
def test_bad_fan_or_mode_is_refused_before_any_request(cloud, core, fan, mode, fragment):
    with make_driver(cloud) as purifier:
        sent = len(cloud.events)
        with pytest.raises(PurifierSettingError, match=fragment) as info:
            purifier.set(True, fan=fan, mode=mode)
        assert len(cloud.events) == sent
    assert isinstance(info.value, ValueError) and str(info.value).startswith(f"{ROLE}: ")


def test_bad_password_is_one_device_error_without_the_secrets(cloud, core, caplog):
    caplog.set_level(logging.DEBUG)
    wrong = "wrong-" + PASSWORD
    purifier = make_driver(cloud, environ={"VESYNC_EMAIL": EMAIL, "VESYNC_PASSWORD": wrong})
    with pytest.raises(DeviceError, match="rejected the e-mail or password") as info:
        purifier.connect()
    shown = [str(info.value), repr(info.value), repr(purifier), caplog.text]
    assert not any(secret in text for text in shown for secret in (EMAIL, wrong, PASSWORD))
    assert "VESYNC_EMAIL/VESYNC_PASSWORD" in str(info.value)
    assert [e.endpoint for e in cloud.events] == ["auth"]  # not retried
    assert not purifier.connected


def test_missing_credentials_name_the_variables_to_set(cloud, core):
    with pytest.raises(DeviceError, match="set VESYNC_PASSWORD or name a credentials_file"):
        make_driver(cloud, environ={"VESYNC_EMAIL": EMAIL}).connect()
    assert cloud.events == []


def test_two_5xx_answers_are_retried_then_the_command_succeeds(cloud, core):
    with make_driver(cloud) as purifier:
        cloud.fail_next(2, status=503)
        purifier.set(True, fan=2)
    assert [e.status for e in bypass_calls(cloud, "setSwitch")] == [503, 503, 200]
    assert cloud.device(core.cid).level == 2


def test_5xx_during_login_is_retried(cloud, core):
    cloud.fail_next(1, status=502, only="auth")
    with make_driver(cloud):
        pass
    assert [(e.endpoint, e.status) for e in cloud.events] == [
        ("auth", 502), ("auth", 200), ("login", 200), ("devices", 200)]


def test_rate_limit_is_retried_with_exponential_backoff(cloud, core):
    with make_driver(cloud, backoff_s=0.05) as purifier:
        cloud.rate_limit_next(2)
        purifier.set(True)
    tries = bypass_calls(cloud, "setSwitch")
    assert [e.code for e in tries] == [-11003000, -11003000, 0]
    first_gap_s, second_gap_s = (b.t_s - a.t_s for a, b in zip(tries, tries[1:], strict=False))
    assert first_gap_s >= 0.05 and second_gap_s >= 0.10
    assert cloud.device(core.cid).enabled


@pytest.mark.parametrize("attempts, backoff_s, total_s, tries", [
    (3, 0.02, 30.0, 3),  # bounded by the count
    (10, 0.08, 0.1, 2),  # bounded by the total time: the second wait (0.16 s) would pass it
])
def test_rate_limit_that_never_clears_gives_up_within_bounds(cloud, core, attempts, backoff_s,
                                                             total_s, tries):
    with make_driver(cloud, retry_attempts=attempts, backoff_s=backoff_s,
                     retry_total_s=total_s) as purifier:
        cloud.rate_limit_next(100)
        with pytest.raises(DeviceError, match=f"rate limited for power on after {tries} tries"):
            purifier.set(True)
    assert len(bypass_calls(cloud, "setSwitch")) == tries


def test_slow_answer_beyond_timeout_raises_timeout_and_the_driver_recovers(cloud, core):
    with make_driver(cloud, timeout="0.3 s") as purifier:
        cloud.delay_next(5.0)
        started_s = time.monotonic()
        with pytest.raises(DeviceTimeoutError, match="did not answer power on within 0.3 s"):
            purifier.set(True)
        assert time.monotonic() - started_s < 1.5
        purifier.set(True, fan=3)
        assert purifier.status().fan == 3


def test_offline_purifier_is_refused_at_connect(cloud):
    cloud.add_purifier(EMAIL, name="Lab purifier", online=False)
    purifier = make_driver(cloud)
    with pytest.raises(DeviceNotConnectedError, match="'Lab purifier' is offline"):
        purifier.connect()
    assert not purifier.connected


def test_purifier_going_offline_mid_run_raises_not_connected(cloud, core):
    with make_driver(cloud) as purifier:
        cloud.set_online(core.cid, False)
        with pytest.raises(DeviceNotConnectedError, match="offline .*power on not done"):
            purifier.set(True, fan=2)
        with pytest.raises(DeviceNotConnectedError, match="offline"):
            purifier.status()


def test_expired_token_is_renewed_by_logging_in_again(cloud, core):
    with make_driver(cloud) as purifier:
        cloud.expire_tokens()
        purifier.set(True, fan=1)
    assert [e.endpoint for e in cloud.events].count("auth") == 2
    assert bypass_calls(cloud, "setSwitch")[0].code == -11001000
    assert cloud.device(core.cid).enabled


def test_device_name_picks_that_purifier_and_an_unknown_name_lists_the_account(cloud, core):
    bedroom = cloud.add_purifier(EMAIL, name="Bedroom")
    with make_driver(cloud, device_name="Bedroom") as purifier:
        purifier.set(True, fan=3)
    assert cloud.device(bedroom.cid).level == 3 and not cloud.device(core.cid).enabled
    with pytest.raises(DeviceNotConnectedError, match=r"no device named 'Attic'.*'Bedroom'"):
        make_driver(cloud, device_name="Attic").connect()


def test_no_core_purifier_on_the_account_is_not_connected(cloud):
    with pytest.raises(DeviceNotConnectedError, match="no core-200s purifier .*no devices"):
        make_driver(cloud).connect()


def private_file(tmp_path: Path, text: str, mode: int) -> Path:
    path = tmp_path / "vesync.credentials"
    path.write_text(text)
    path.chmod(mode)
    return path


def test_credentials_from_a_private_file(cloud, core, tmp_path):
    path = private_file(tmp_path, f"{EMAIL}\n{PASSWORD}\n", 0o600)
    with make_driver(cloud, environ={}, credentials_file=str(path)) as purifier:
        purifier.set(True)
    assert cloud.device(core.cid).enabled


def test_credentials_from_the_variables_the_profile_names(cloud, core):
    environ = {"LAB_VS_USER": EMAIL, "LAB_VS_PASS": PASSWORD}
    with make_driver(cloud, environ=environ, email_env="LAB_VS_USER",
                     password_env="LAB_VS_PASS") as purifier:
        purifier.set(True)
    assert cloud.device(core.cid).enabled


@pytest.mark.parametrize("mode", [0o644, 0o640])
def test_credentials_file_readable_by_others_is_refused_before_any_request(cloud, core,
                                                                           tmp_path, mode):
    path = private_file(tmp_path, f"{EMAIL}\n{PASSWORD}\n", mode)
    with pytest.raises(DeviceError, match=f"open to group or others .*chmod 600 {path}") as info:
        make_driver(cloud, environ={}, credentials_file=str(path)).connect()
    assert PASSWORD not in str(info.value) and EMAIL not in str(info.value)
    assert cloud.events == []


def test_close_leaves_no_loop_thread_running(cloud, core):
    purifier = make_driver(cloud)
    purifier.connect()
    ours = [t for t in threading.enumerate() if t.name == f"aerosafe-vesync-{ROLE}"]
    assert len(ours) == 1 and ours[0].is_alive()
    purifier.close()
    assert not ours[0].is_alive() and not purifier.connected
    purifier.close()  # twice is harmless
    with pytest.raises(DeviceNotConnectedError, match="connect"):
        purifier.status()


def test_unreachable_cloud_is_not_connected_after_the_bounded_tries(cloud):
    url = cloud.url
    cloud.__exit__()
    purifier = make_driver(cloud, base_url=url, retry_attempts=2)
    with pytest.raises(DeviceNotConnectedError, match="unreachable for login after 2 tries"):
        purifier.connect()


def test_registry_driver_pointed_at_the_emulator_and_the_map_restored(cloud, core):
    saved = dict(const.REGION_API_MAP)
    settings = VesyncSettings(driver="vesync", model="core-200s")
    purifier = open_device(ROLE, settings, DeviceContext(environ=ENV))
    assert isinstance(purifier, VesyncPurifier) and purifier.base_url is None
    with pyvesync_pointed_at(cloud.url), purifier:
        assert set(const.REGION_API_MAP.values()) == {cloud.url}
        purifier.set(True, fan=2)
    assert saved == const.REGION_API_MAP
    assert cloud.device(core.cid).level == 2


def test_messages_from_the_cloud_are_scrubbed_of_the_secrets():
    from aerosafe_daq.devices.vesync import _scrubber

    scrub = _scrubber(EMAIL, PASSWORD)
    assert scrub(f"login failed for {EMAIL} with {PASSWORD}") == "login failed for *** with ***"
