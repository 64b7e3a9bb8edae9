"""Named faults that ``umi simulate --fault NAME`` injects, each recorded in the ground truth.

Every fault is one thing that goes wrong on real rigs. Each entry says where it lands: ``script``
changes what happens, ``frames`` and ``tracker`` change what is recorded, ``files`` damages what
was written afterwards (so the files stay exactly what a broken recorder leaves behind).
"""

from __future__ import annotations

FAULTS: dict[str, tuple[str, str]] = {
    # name: (where, what it does)
    "stuck_gripper": ("script", "the right gripper stays open the whole session"),
    "frozen_frames": ("frames", "the right camera repeats one image for 1.5 s"),
    "motion_blur": ("frames", "the right camera's images are badly blurred for 2 s"),
    "overexposure": ("frames", "the right camera is overexposed for 2 s"),
    "underexposure": ("frames", "the right camera is underexposed for 2 s"),
    "tag_occlusion": ("frames", "one right finger tag is hidden for 2 s"),
    "long_tracking_loss": ("tracker", "the right gripper tracker loses tracking for 3 s"),
    "tracker_never_valid": ("tracker", "the left gripper tracker never gets a valid pose"),
    "tracker_unplugged": (
        "tracker",
        "the right gripper tracker disconnects at 60 % of the session",
    ),
    "universe_shift": ("tracker", "every tracker pose jumps by one rigid transform at mid-session"),
    "swapped_trackers": ("files", "session.json gives the right tracker's serial the left role"),
    "truncated_video": ("files", "the right camera's MP4 is cut at 60 % of its bytes"),
    "missing_video": ("files", "the right camera's MP4 is missing"),
    "missing_timestamp_lines": ("files", "the last 5 % of the right timestamps file is missing"),
    "extra_timestamp_lines": ("files", "the right timestamps file has 15 lines more than frames"),
    "non_monotonic_timestamps": ("files", "two right timestamp lines go back in time"),
    "corrupt_tracker_rows": ("files", "a dozen right tracker rows are NaN, garbled or short"),
    "corrupt_session_json": ("files", "session.json is cut off mid-way"),
    "unknown_tracker_serial": ("files", "a pose log of a tracker that session.json does not list"),
}


def check_faults(names: list[str] | tuple[str, ...]) -> None:
    unknown = sorted(set(names) - set(FAULTS))
    if unknown:
        raise ValueError(
            f"unknown fault(s) {', '.join(unknown)}; known: {', '.join(sorted(FAULTS))}"
        )
