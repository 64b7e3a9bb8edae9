"""Settings of the pose fusion. The codes it gives rejected samples are
``schemas.fusion_decisions.Reject`` (re-exported here), shared with the episode MCAP, viewer and QC.

Every number here comes from the physics of a hand-held gripper and of VIVE tracking, never from the
simulator's noise model; the docstring of each says where it comes from. Units: metres, radians,
seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

from scipy.stats import chi2

from schemas.fusion_decisions import Reject
from umi_ingest.fusion.chain import jerk_psd

__all__ = ["FusionConfig", "Reject"]


@dataclass(frozen=True)
class FusionConfig:
    """Noise model, gates and track rules of :func:`umi_ingest.fusion.fuse.fuse_tracker`."""

    # Measurement noise (1-sigma per axis). VIVE poses jitter by tenths of a millimetre and a few
    # hundredths of a degree: the real handheld tracker of fixtures/vive_libsurvive, in motion,
    # 0.15-0.27 mm and 0.03-0.05 deg (robust spread of its residuals to local cubic fits), tails
    # of ~1.5 mm and ~0.3 deg at p99. Generous upper bounds of the core, not of the tails: the
    # tails are what the gate is for.
    pos_noise_m: float = 0.0005
    rot_noise_rad: float = math.radians(0.1)

    # Process noise, white jerk of power spectral density jerk^2 * timescale: averaged over
    # jerk_timescale, the jerk of the motion has an RMS of about hand_jerk. Measured on the real
    # handheld tracker of fixtures/vive_libsurvive (local cubic fits over +-50 ms): p99 jerk
    # 100-270 m/s^3 and 700-1600 rad/s^3, accelerations up to 12 m/s^2 and 70 rad/s^2. A model
    # tighter than the hand rejects real motion as glitches; a looser one lets glitches through.
    hand_jerk_mps3: float = 200.0
    hand_ang_jerk_radps3: float = 1500.0
    jerk_timescale_s: float = 0.1

    # Prior on the rates when a track starts (nothing known but what a hand can do: the real
    # fixture peaks at 2.1 m/s and 4.7 rad/s); accelerations start at hand_jerk * timescale.
    init_speed_mps: float = 1.5
    init_ang_speed_radps: float = 5.0

    # Mahalanobis gate on the 3-D innovation: chi-square with 3 degrees of freedom. A false
    # rejection costs one sample of ~200 per second, a false acceptance pulls the track, so the
    # gate is wide for noise (4.6 sigma) and still tight for jumps: with the models above it
    # passes 4 mm and 1 deg 5 ms after the last accepted sample, 14 mm and 5 deg after 20 ms
    # (as far as a hand can go off the prediction in that time).
    gate_probability: float = 0.9999

    # A track is trusted once it has this many mutually consistent samples (20-50 ms at VIVE
    # rates): a lone outlier or an outlier pair can never start one.
    confirm_samples: int = 5

    # A track that contradicts its neighbour (it began or ended in a jump that the other track
    # did not follow) and lasts less than this is a solver glitch, not motion: real VIVE solvers
    # converge to a wrong solution for up to ~0.4 s at start-up (fixtures/vive_libsurvive).
    min_track_s: float = 0.5

    # Adaptive measurement noise. The gate's R is the larger of the nominal noise above and what
    # the innovations of the last ``noise_window`` trusted samples say (their median, so bursts of
    # glitches shorter than half the window do not count), capped at these: a libsurvive correction
    # sawtooth (drift of up to 0.6 m/s snapped back by 5-11 mm every 8-20 ms) is ~3 mm RMS per
    # axis, mocap-derived jitter ~1 deg in all; VIVE glitches are centimetres and tens of degrees, and the
    # cap keeps them far outside the widest gate (3 mm * 4.6 ~ 14 mm, 1 deg * 4.6 ~ 5 deg).
    max_pos_noise_m: float = 0.003
    max_rot_noise_rad: float = math.radians(1.0)
    noise_window: int = 48

    # What no hand-held gripper does: the fastest wrist motions measured on people (throwing,
    # racket sports) reach ~2000-3000 deg/s for a few tens of milliseconds, manipulation stays
    # under ~1000 deg/s and ~3 m/s (the real handheld tracker of fixtures/vive_libsurvive peaks at
    # 2.1 m/s and 270 deg/s); fused rates above these are a filter extrapolating through missing
    # support, and the span is invalid rather than smoothed through. Accelerations bound how far
    # the motion can leave the interpolation between two accepted samples (the support variance):
    # the real tracker's p99 is ~12 m/s^2 and ~70 rad/s^2, its fastest moments twice that.
    max_speed_mps: float = 10.0
    max_ang_speed_radps: float = math.radians(3000.0)
    max_accel_mps2: float = 25.0
    max_ang_accel_radps2: float = 150.0
    # An accepted sample this far from both neighbours is lone: six VIVE intervals at 200 Hz, when
    # the gate has widened to centimetres and degrees and a wrong solution can pass it.
    sparse_gap_s: float = 0.03

    # Solver spins (libsurvive): the orientation steps by a near-constant angle per update about a
    # fixed axis for 0.5-1 s, whatever the 2-14 ms interval. A real rotation's step scales with
    # the interval. Over ``spin_window`` consecutive steps of at least ``spin_min_step_rad`` each
    # (steps of a degree or more per update at 200-1000 Hz mean > ~200 deg/s), a spin is when a
    # constant step fits the steps ``spin_fit_ratio`` times better than a step proportional to
    # the interval, or when the window turns about one axis by more than a wrist can (a full
    # turn).
    spin_window: int = 12
    spin_min_step_rad: float = math.radians(2.0)
    spin_fit_ratio: float = 4.0
    spin_max_turn_rad: float = 2.0 * math.pi

    def __post_init__(self) -> None:
        if self.confirm_samples < 2:
            raise ValueError("confirm_samples must be >= 2: a track is smoothed between samples")
        if not 0.0 < self.gate_probability < 1.0:
            raise ValueError("gate_probability must lie in (0, 1)")

    @cached_property
    def gate(self) -> float:
        """Squared Mahalanobis distance above which a sample is rejected."""
        return float(chi2.ppf(self.gate_probability, 3))

    @cached_property
    def q_pos(self) -> float:
        return jerk_psd(self.hand_jerk_mps3, self.jerk_timescale_s)

    @cached_property
    def q_rot(self) -> float:
        return jerk_psd(self.hand_ang_jerk_radps3, self.jerk_timescale_s)

    @property
    def init_accel_mps2(self) -> float:
        return self.hand_jerk_mps3 * self.jerk_timescale_s

    @property
    def init_ang_accel_radps2(self) -> float:
        return self.hand_ang_jerk_radps3 * self.jerk_timescale_s

    @cached_property
    def r_pos(self) -> float:
        return self.pos_noise_m**2

    @cached_property
    def r_rot(self) -> float:
        return self.rot_noise_rad**2

    @cached_property
    def r_pos_max(self) -> float:
        return self.max_pos_noise_m**2

    @cached_property
    def r_rot_max(self) -> float:
        return self.max_rot_noise_rad**2
