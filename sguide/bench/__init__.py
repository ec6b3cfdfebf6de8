"""`sguide bench NAME`: each module here has `main(argv) -> int`, prints human-readable
lines and, as its last line, one JSON object with its figures and its in-run reference."""

NAMES = (
    "env",
    "learner",
    "replay",
    "transport",
    "system",
    "viz",
    "faults",
    "fuzz",
    "soak",
    "time-to-success",
    "robot",
    "scale",
)
