"""The sim's acoustics: a cough's sound at the testbed's microphone array, by pyroomacoustics.

:func:`render_at_array` places any mono signal at a 3-D point of a ``ShoeBox`` of the room's
size and renders what each microphone of the array hears (layout:
:func:`aerosafe_daq.audio.localize.mic_positions`): image sources up to the order the RT60
needs, wall absorption from the RT60 by Sabine's formula (``pyroomacoustics.inverse_sabine``),
then white background noise at a set SNR. :func:`cough_sound` is the sim's cough (the synthetic
cough model of :mod:`.synth`), :func:`cough_burst` a broadband cough-like test signal, and
:func:`cough_source_m` the usual source point, a cell's centre at mouth height.

pyroomacoustics is imported when rendering, so the module loads without it (``audio`` extra).
"""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, sosfilt

from ..errors import AerosafeError
from ..protocol.testbed import Testbed
from .localize import MOUTH_HEIGHT_M, mic_positions

SAMPLERATE_HZ = 16000
RT60_S = 0.4
SNR_DB = 20.0
LEAD_S = 0.05
"""Background noise before the source starts, in every render."""


class RenderError(AerosafeError, ValueError):
    """A render cannot be made: no array, a source outside the room, an impossible RT60."""


def cough_sound(samplerate_hz: int = SAMPLERATE_HZ, seed: int = 0) -> np.ndarray:
    """A cough as :mod:`.synth` makes them (one cougher per ``seed``: formants, decay, a weak
    voice or none), peak 1, at ``samplerate_hz``: the sound the sim's cougher makes, so a
    detector trained on synthetic clips hears the sim's coughs."""
    from .frontend import to_mono_16k
    from .synth import cough

    rng = np.random.default_rng(seed)
    formants = np.array([rng.uniform(450, 750), rng.uniform(1000, 1600),
                         rng.uniform(2200, 2900)])
    x = cough(rng, formants, rng.uniform(90, 200), 0.45, False, decay_s=0.2,
              bandwidth_hz=120.0, explosive=0.5)
    if samplerate_hz != 16000:
        x = to_mono_16k(x, 16000, samplerate_hz)
    # the explosive phase is broadband turbulence as well: it is what the array localizes
    burst = cough_burst(samplerate_hz, duration_s=0.08, seed=seed)
    x[:len(burst)] += 0.7 * burst
    return x / np.max(np.abs(x))


def cough_burst(samplerate_hz: int = SAMPLERATE_HZ, duration_s: float = 0.4,
                seed: int = 0) -> np.ndarray:
    """A cough-like burst: band-passed noise (200-6000 Hz), a 5 ms attack and a decay that
    halves the level every ``duration_s / 6``, peak 1. For tests and the sim, not for training."""
    rng = np.random.default_rng(seed)
    n = max(1, round(duration_s * samplerate_hz))
    t = np.arange(n) / samplerate_hz
    nyquist = samplerate_hz / 2
    sos = butter(4, [200 / nyquist, min(6000, 0.45 * samplerate_hz) / nyquist], "bandpass",
                 output="sos")
    noise = sosfilt(sos, rng.standard_normal(n))
    envelope = np.minimum(t / 0.005, 1.0) * 0.5 ** (t / (duration_s / 6))
    burst = noise * envelope
    return burst / np.max(np.abs(burst))


def cough_source_m(testbed: Testbed, cell: tuple[int, int],
                   height_m: float = MOUTH_HEIGHT_M) -> tuple[float, float, float]:
    """The centre of ``cell`` at ``height_m``: where a cougher standing there coughs from."""
    x, y = testbed.cell_center_m(cell)
    return (x, y, float(height_m))


def render_at_array(signal: np.ndarray, source_m: tuple[float, float, float], testbed: Testbed,
                    samplerate_hz: int = SAMPLERATE_HZ, rt60_s: float = RT60_S,
                    snr_db: float | None = SNR_DB, seed: int = 0,
                    max_order: int | None = None) -> np.ndarray:
    """``(channels, samples)`` float audio of ``signal`` played at ``source_m``, at the array.

    The source starts after :data:`LEAD_S` of background; the render runs until the room's
    response has died out. ``snr_db`` sets the white noise against the mean power of the
    noise-free render over its samples above 1 % of its peak (``None``: no noise).
    ``max_order`` overrides the image-source order ``inverse_sabine`` gives for ``rt60_s``."""
    if testbed.microphone is None:
        raise RenderError(f"testbed {testbed.name!r} has no microphone array: add "
                          "microphone: {position_m, radius_m, channels} to its file")
    size = np.asarray(testbed.room.size_m, float)
    source = np.asarray(source_m, float)
    if source.shape != (3,) or np.any(source <= 0) or np.any(source >= size):
        raise RenderError(f"source position {list(source_m)} m is not inside the room "
                          f"(0-{size[0]:g} x 0-{size[1]:g} x 0-{size[2]:g} m)")
    import pyroomacoustics as pra

    try:
        absorption, order = pra.inverse_sabine(rt60_s, size.tolist())
    except ValueError as exc:
        raise RenderError(f"RT60 {rt60_s:g} s is not possible in a {size[0]:g} x {size[1]:g} x "
                          f"{size[2]:g} m room ({exc})") from None
    room = pra.ShoeBox(size.tolist(), fs=samplerate_hz, materials=pra.Material(absorption),
                       max_order=order if max_order is None else max_order)
    lead = np.zeros(round(LEAD_S * samplerate_hz))
    room.add_source(source.tolist(), signal=np.concatenate([lead, np.asarray(signal, float)]))
    room.add_microphone_array(mic_positions(testbed.microphone).T)
    room.simulate()
    audio = np.array(room.mic_array.signals, float)
    if snr_db is not None:
        active = np.abs(audio) > 0.01 * np.max(np.abs(audio))
        power = float(np.mean(audio[active] ** 2))
        rng = np.random.default_rng(seed)
        audio = audio + rng.normal(0.0, np.sqrt(power / 10 ** (snr_db / 10)), audio.shape)
    return audio
