"""Every filter kind in one place: its name in text and tables, its colour in the lab and the
plots, and whether it is classical (built from a particle count) or neural (loaded from a
checkpoint). GUI, results and plots read these; nothing else keeps its own copy."""

from __future__ import annotations

Color = tuple[int, int, int]

CLASSICAL_KINDS = ("pf", "mkf")
NEURAL_KINDS = ("mepfrnn", "mepfrnn-w", "mepfrnn-s", "pfrnn", "heavygru", "ensemblegru")

#: How each kind is written for people (the kind strings are for files and flags).
TITLES: dict[str, str] = {
    "pf": "PF",
    "mkf": "MKF",
    "mepfrnn": "mePFRNN",
    "mepfrnn-w": "mePFRNN-W",
    "mepfrnn-s": "mePFRNN-S",
    "pfrnn": "PFRNN",
    "heavygru": "HeavyGRU",
    "ensemblegru": "EnsembleGRU",
}

#: The colour of every kind (RGB 0-255), in the lab and in the plots.
COLORS: dict[str, Color] = {
    "pf": (230, 126, 34),
    "mkf": (142, 68, 173),
    "mepfrnn": (41, 128, 185),
    "mepfrnn-w": (232, 67, 147),
    "mepfrnn-s": (0, 172, 193),
    "pfrnn": (39, 174, 96),
    "heavygru": (192, 57, 43),
    "ensemblegru": (160, 110, 60),
}
UNKNOWN_COLOR: Color = (127, 127, 127)


def title(kind: str) -> str:
    return TITLES.get(kind, kind)


def color(kind: str) -> Color:
    return COLORS.get(kind, UNKNOWN_COLOR)


def display_name(kind: str, particles: int | None = None) -> str:
    """``PF (200)`` for the classical filters, ``mePFRNN`` for the neural ones."""
    if kind in CLASSICAL_KINDS and particles is not None:
        return f"{title(kind)} ({particles:,})".replace(",", " ")
    return title(kind)
