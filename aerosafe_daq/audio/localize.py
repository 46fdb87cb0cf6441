"""Where a cough came from: GCC-PHAT delays, a least-squares direction, a grid cell.

The pipeline of REFERENCE.md section 9, which beat SRP and MUSIC on this array:

- :func:`pair_delays`: the time difference of arrival of every microphone pair (all six for
  four microphones) by GCC-PHAT, the cross-correlation upsampled ``interp`` times (16 by
  default): across a 64 mm array the largest delay is only about 3 samples at 16 kHz;
- :func:`estimate_direction`: the unit vector from the array towards the source that best
  explains those delays (far field, least squares). The array is flat, so the delays give only
  the direction's horizontal part; its vertical part follows from the unit length, on the side
  of the array the source is on (below, for an array on the ceiling);
- :func:`cell_for_direction`: that direction from the array's position intersected with the
  horizontal plane at mouth height, clipped to the room, and the grid cell the point lies in;
- :func:`onset_window`: the 20 ms around the sound's onset, which :func:`localize` uses: only
  the direct sound comes first; later samples mix in the room's echoes, which bias the delays
  (on the sim at RT60 0.4 s the whole of a 1 s block gave a median direction error of 11 deg,
  the onset window 2.5 deg);
- :func:`localize` does all of it for one ``(channels, samples)`` block.

Array geometry (:func:`mic_positions`): the testbed's ``microphone`` entry gives the array's
centre ``position_m``, ``radius_m`` and ``channels``; the microphones lie on a horizontal circle
of that radius, channel ``k`` at azimuth ``360 * k / channels`` degrees, counted from ``+x``
(east) towards ``+y`` (north), i.e. anticlockwise seen from above. For four channels: 0 east,
1 north, 2 west, 3 south. The sim's rendering (:mod:`aerosafe_daq.audio.render`) uses the same
layout; a real array must be wired (or its channels reordered) to match.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from ..errors import AerosafeError
from ..protocol.testbed import MicArray, Testbed

SPEED_OF_SOUND_M_PER_S = 343.0
"""In air at about 20 degrees C."""
INTERP = 16
"""Upsampling of the GCC-PHAT cross-correlation (REFERENCE.md section 9)."""
MOUTH_HEIGHT_M = 1.2
"""Height of the cougher's mouth: the sim's (``aerosafe_daq.sim.world.MOUTH_HEIGHT_M``)."""
MIN_BLOCK_S = 0.01
"""Shortest block localized."""
ONSET_WINDOW_S = 0.02
"""Length of the window :func:`localize` cuts at the onset (measured best of 10-30 ms)."""
ONSET_PRE_S = 0.01
"""How much of that window lies before the first loud frame (the onset is found late)."""
_FRAME_S = 0.0025
_ONSET_RISE = 0.05  # onset: the first frame 5 % of the way from the noise floor to the peak
_EDGE_M = 1e-9  # keeps a point on the far wall inside the last cell


class LocalizationError(AerosafeError, ValueError):
    """A block cannot be localized: wrong shape, too short, silent, or no array geometry."""


@dataclass(frozen=True)
class Localization:
    """Where one sound came from, in the testbed's room frame."""

    direction: np.ndarray
    """Unit vector from the array's centre towards the source."""
    point_m: tuple[float, float, float]
    """The direction's crossing of the mouth-height plane, clipped to the room."""
    cell: tuple[int, int]
    """``(row, col)`` of ``point_m``."""
    delays_s: np.ndarray
    """``t_j - t_i`` for each pair ``(i, j)`` of :func:`mic_pairs`, seconds."""

    @property
    def azimuth_deg(self) -> float:
        """Horizontal angle from east (``+x``) towards north (``+y``), -180 to 180."""
        return float(np.degrees(np.arctan2(self.direction[1], self.direction[0])))

    @property
    def elevation_deg(self) -> float:
        """Angle above the horizontal (negative: below the array)."""
        return float(np.degrees(np.arcsin(np.clip(self.direction[2], -1.0, 1.0))))


def mic_positions(array: MicArray) -> np.ndarray:
    """``(channels, 3)`` microphone positions in the room frame (layout: module docstring)."""
    k = np.arange(array.channels)
    angle = 2 * np.pi * k / array.channels
    offsets = array.radius_m * np.column_stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)])
    return np.asarray(array.position_m, float) + offsets


def mic_pairs(channels: int) -> list[tuple[int, int]]:
    """Every microphone pair ``(i, j)``, ``i < j``, in the order delays are reported."""
    return list(combinations(range(channels), 2))


def gcc_phat(signal: np.ndarray, reference: np.ndarray, samplerate_hz: float,
             max_delay_s: float, interp: int = INTERP) -> float:
    """How much later ``signal`` arrives than ``reference`` (s), by GCC-PHAT.

    The peak is searched within ``+-max_delay_s`` on a cross-correlation upsampled ``interp``
    times (zero-padding the cross-spectrum)."""
    n = len(signal) + len(reference)
    cross = np.fft.rfft(signal, n) * np.conj(np.fft.rfft(reference, n))
    cross /= np.abs(cross) + 1e-12
    cc = np.fft.irfft(cross, n * interp)
    max_shift = min(int(np.ceil(interp * samplerate_hz * max_delay_s)), n * interp // 2)
    window = np.concatenate([cc[-max_shift:], cc[:max_shift + 1]]) if max_shift else cc[:1]
    return float(np.argmax(window) - max_shift) / (interp * samplerate_hz)


def pair_delays(block: np.ndarray, samplerate_hz: float, array: MicArray,
                interp: int = INTERP) -> np.ndarray:
    """``t_j - t_i`` (s) for every pair ``(i, j)`` of :func:`mic_pairs`, by :func:`gcc_phat`.

    The search is bounded by the pair's spacing over the speed of sound, plus a sample."""
    x = _checked(block, samplerate_hz, array)
    mics = mic_positions(array)
    delays = []
    for i, j in mic_pairs(array.channels):
        max_delay_s = np.linalg.norm(mics[j] - mics[i]) / SPEED_OF_SOUND_M_PER_S
        delays.append(gcc_phat(x[j], x[i], samplerate_hz, max_delay_s + 1 / samplerate_hz,
                               interp))
    return np.asarray(delays)


def direction_from_delays(delays_s: np.ndarray, array: MicArray,
                          below: bool = True) -> np.ndarray:
    """The unit vector towards a far source that best explains the pair delays.

    A plane wave from direction ``u`` reaches microphone ``m`` at ``-m . u / c``, so each pair
    gives ``(m_j - m_i) . u = -c (t_j - t_i)``: least squares in the array's plane, then the
    vertical part from ``|u| = 1`` on the side ``below`` says (the plane's sign is not
    observable from a flat array). A horizontal part longer than 1 (noise) is shrunk to 1."""
    mics = mic_positions(array)
    a = np.array([mics[j, :2] - mics[i, :2] for i, j in mic_pairs(array.channels)])
    b = -SPEED_OF_SOUND_M_PER_S * np.asarray(delays_s, float)
    horizontal, *_ = np.linalg.lstsq(a, b, rcond=None)
    length = float(np.hypot(*horizontal))
    if length > 1.0:
        horizontal, length = horizontal / length, 1.0
    vertical = np.sqrt(1.0 - length ** 2) * (-1.0 if below else 1.0)
    return np.array([horizontal[0], horizontal[1], vertical])


def estimate_direction(block: np.ndarray, samplerate_hz: float, array: MicArray,
                       below: bool = True, interp: int = INTERP) -> np.ndarray:
    """Unit vector from the array towards the source of ``block`` (``(channels, samples)``)."""
    return direction_from_delays(pair_delays(block, samplerate_hz, array, interp), array, below)


def cell_for_direction(direction: np.ndarray, testbed: Testbed,
                       mouth_height_m: float = MOUTH_HEIGHT_M
                       ) -> tuple[tuple[float, float, float], tuple[int, int]]:
    """Where ``direction`` from the array crosses the mouth-height plane, and its cell.

    A direction that never reaches the plane (level with, or pointing away from it) is taken
    to the room's wall along its horizontal part; the point is clipped to the room's floor."""
    array = _array(testbed)
    origin = np.asarray(array.position_m, float)
    u = np.asarray(direction, float)
    size = np.asarray(testbed.room.size_m, float)
    drop = mouth_height_m - origin[2]
    if u[2] * drop > 1e-9:
        point = origin + (drop / u[2]) * u
    else:  # to the wall: far enough along the horizontal part, then clipped
        horizontal = np.array([u[0], u[1], 0.0])
        norm = np.linalg.norm(horizontal)
        step = horizontal / norm * float(np.hypot(size[0], size[1])) if norm > 0 else 0.0
        point = origin + step
        point[2] = mouth_height_m
    x = float(np.clip(point[0], 0.0, size[0] - _EDGE_M))
    y = float(np.clip(point[1], 0.0, size[1] - _EDGE_M))
    dx, dy = testbed.cell_size_m
    cell = (min(int(y // dy), testbed.grid.rows - 1), min(int(x // dx), testbed.grid.cols - 1))
    return (x, y, float(mouth_height_m)), cell


def onset_window(block: np.ndarray, samplerate_hz: float, window_s: float = ONSET_WINDOW_S,
                 pre_s: float = ONSET_PRE_S) -> np.ndarray:
    """The ``window_s`` of ``block`` (``(channels, samples)``) starting ``pre_s`` before its
    loudest sound's onset: the first 2.5 ms frame whose energy (all channels) rises 5 % of
    the way from the block's noise floor (10th percentile of frames) to its loudest frame.
    A sound near the block's end gets the block's last ``window_s``."""
    x = np.asarray(block, float)
    frame = max(1, round(_FRAME_S * samplerate_hz))
    usable = x.shape[1] // frame * frame
    if usable == 0:
        return x
    energy = (x[:, :usable] ** 2).sum(axis=0).reshape(-1, frame).sum(axis=1)
    floor = float(np.percentile(energy, 10))
    first = int(np.argmax(energy > floor + _ONSET_RISE * (energy.max() - floor)))
    length = round(window_s * samplerate_hz)
    start = max(0, min(first * frame - round(pre_s * samplerate_hz), x.shape[1] - length))
    return x[:, start:start + length]


def localize(block: np.ndarray, samplerate_hz: float, testbed: Testbed,
             mouth_height_m: float = MOUTH_HEIGHT_M, window_s: float | None = ONSET_WINDOW_S,
             interp: int = INTERP) -> Localization:
    """Direction, mouth-height point and grid cell of the loudest sound in ``block``.

    ``block`` is ``(channels, samples)`` in the channel order of :func:`mic_positions`, any
    numeric dtype, at least :data:`MIN_BLOCK_S` long, holding one cough (e.g. the detector's
    0.96 s window). The delays come from its :func:`onset_window` of ``window_s`` (``None``:
    the whole block)."""
    array = _array(testbed)
    x = _checked(block, samplerate_hz, array)
    if window_s is not None:
        x = onset_window(x, samplerate_hz, window_s)
    delays = pair_delays(x, samplerate_hz, array, interp)
    below = mouth_height_m < array.position_m[2]
    u = direction_from_delays(delays, array, below)
    point, cell = cell_for_direction(u, testbed, mouth_height_m)
    return Localization(u, point, cell, delays)


def _array(testbed: Testbed) -> MicArray:
    if testbed.microphone is None:
        raise LocalizationError(f"testbed {testbed.name!r} has no microphone array: add "
                                "microphone: {position_m, radius_m, channels} to its file")
    if testbed.microphone.channels < 3:
        raise LocalizationError(f"testbed {testbed.name!r}: a direction needs at least 3 "
                                f"microphones, its array has {testbed.microphone.channels}")
    return testbed.microphone


def _checked(block: np.ndarray, samplerate_hz: float, array: MicArray) -> np.ndarray:
    x = np.asarray(block)
    if x.ndim != 2 or x.shape[0] != array.channels:
        raise LocalizationError(f"audio block of shape {x.shape}: expected (channels, samples) "
                                f"with {array.channels} channels, the testbed's array (transpose "
                                "a (samples, channels) block first)")
    if samplerate_hz <= 0:
        raise LocalizationError(f"sample rate {samplerate_hz} Hz: must be positive")
    need = int(np.ceil(MIN_BLOCK_S * samplerate_hz))
    if x.shape[1] < need:
        raise LocalizationError(f"audio block of {x.shape[1]} samples is too short to localize: "
                                f"at least {need} ({MIN_BLOCK_S * 1e3:g} ms at "
                                f"{samplerate_hz:g} Hz) are needed")
    x = x.astype(float)
    x -= x.mean(axis=1, keepdims=True)
    if not np.all(np.any(x != 0, axis=1)):
        raise LocalizationError("audio block has a silent channel: check the microphone's "
                                "wiring and gain")
    return x
