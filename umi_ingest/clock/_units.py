"""Time units of the clock alignment: every time is int64 nanoseconds."""

MS = 1_000_000  # ns
SECOND = 1_000_000_000  # ns
