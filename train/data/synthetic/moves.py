"""The three styles' move libraries: key poses reached on successive beats.

A move is a list of key poses, one per beat (repeated to fill a bar). A key pose names the
parameters of ``body.PARAMS`` it sets (others rest at ``body.NEUTRAL``); the choreographer
scales it by the music's intensity. ``hop`` in a key means "jump between this beat and the
next"; ``step`` sets where the hips travel to. ``min_intensity`` keeps big moves for loud
music.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Move:
    name: str
    keys: tuple[dict, ...]
    min_intensity: float = 0.0
    weight: float = 1.0


def arms(r_sh=None, r_el=None, l_sh=None, l_el=None, r_wr=None, l_wr=None, **extra) -> dict:
    out = dict(extra)
    for k, v in (
        ("r_shoulder", r_sh),
        ("r_elbow", r_el),
        ("l_shoulder", l_sh),
        ("l_elbow", l_el),
        ("r_wrist", r_wr),
        ("l_wrist", l_wr),
    ):
        if v is not None:
            out[k] = v
    return out


def legs(r_hip=None, r_knee=None, l_hip=None, l_knee=None) -> dict:
    out = {}
    for k, v in (("r_hip", r_hip), ("r_knee", r_knee), ("l_hip", l_hip), ("l_knee", l_knee)):
        if v is not None:
            out[k] = v
    return out


# --- popping: robotic angles held still, isolations, hits on the beat ------------------
POPPING = (
    Move("dime_stops", (arms(90, 0, 15, -15), arms(90, 90, 15, -15), arms(45, 90, 15, -15), arms(45, 135, 15, -15))),
    Move("king_tut", (arms(90, 90, 90, -90), arms(90, -90, 90, 90), arms(0, 90, 90, -90), arms(90, 90, 0, 90))),
    Move(
        "robot",
        (
            arms(0, 90, 0, 45, lean=-4),
            arms(0, 45, 0, 90, lean=4),
            arms(0, 90, 0, 45, head_turn=30),
            arms(0, 45, 0, 90, head_turn=-30),
        ),
    ),
    Move(
        "chest_isolation",
        (
            arms(30, 60, 30, 60, lean=7, head_tilt=-10),
            arms(30, 60, 30, 60, lean=-7, head_tilt=10),
            arms(30, 60, 30, 60, lean=7, head_tilt=-10),
            arms(30, 60, 30, 60, lean=0),
        ),
    ),
    Move(
        "head_slides",
        (
            arms(45, 100, 45, 100, head_turn=40),
            arms(45, 100, 45, 100, head_turn=-40),
            arms(45, 100, 45, 100, head_tilt=18),
            arms(45, 100, 45, 100, head_tilt=-18),
        ),
    ),
    Move(
        "freeze",
        (
            arms(135, 45, 45, -90, lean=6, head_turn=35),
            arms(135, 45, 45, -90, lean=6, head_turn=35),
            arms(45, 90, 135, 45, lean=-6, head_turn=-35),
            arms(45, 90, 135, 45, lean=-6, head_turn=-35),
        ),
        min_intensity=0.3,
    ),
    Move(
        "glide",
        (
            arms(15, 90, 15, 90, step=-0.09, **legs(5, 30, 20, 10)),
            arms(15, 90, 15, 90, step=-0.03, **legs(20, 10, 5, 30)),
            arms(15, 90, 15, 90, step=0.03, **legs(5, 30, 20, 10)),
            arms(15, 90, 15, 90, step=0.09, **legs(20, 10, 5, 30)),
        ),
        min_intensity=0.15,
    ),
    # Footwork so that a popper travels and steps, not only its arms (real poppers walk out
    # their hits): a step to each side with the free leg lifted, arms in a hit.
    Move(
        "walk_out",
        (
            arms(90, 90, 20, -20, step=-0.08, **legs(5, 5, 30, 45)),
            arms(20, -20, 90, 90, step=-0.08),
            arms(20, -20, 90, 90, step=0.08, **legs(30, 45, 5, 5)),
            arms(90, 90, 20, -20, step=0.08),
        ),
        weight=1.5,
    ),
    Move(
        "twist_flex",
        (
            arms(90, 90, 90, 90, turn=30),
            arms(90, -90, 90, -90, turn=-30),
            arms(135, 0, 45, 0, turn=0),
            arms(45, 0, 135, 0),
        ),
    ),
)

# --- locking: big points and locks held for a beat, wrist rolls, knee drops, bounce ----
LOCKING = (
    Move(
        "point",
        (
            arms(140, 0, 15, -30, lean=-6),
            arms(140, 0, 15, -30, lean=-6),
            arms(15, -30, 140, 0, lean=6),
            arms(15, -30, 140, 0, lean=6),
        ),
    ),
    Move(
        "lock",
        (
            arms(85, 115, 85, 115, r_shrug=0.03, l_shrug=0.03),
            arms(20, -20, 20, -20),
            arms(85, 115, 85, 115, r_shrug=0.03, l_shrug=0.03),
            arms(160, 20, 160, 20),
        ),
    ),
    Move(
        "wrist_roll",
        (
            arms(25, -110, 25, -70, r_wr=60, l_wr=-60),
            arms(35, -70, 35, -110, r_wr=-60, l_wr=60),
            arms(25, -110, 25, -70, r_wr=60, l_wr=-60),
            arms(35, -70, 35, -110, r_wr=-60, l_wr=60),
        ),
    ),
    Move(
        "knee_drop",
        (
            arms(60, 0, 60, 0, **legs(50, 65, 50, 65)),
            arms(60, 0, 60, 0, **legs(50, 65, 50, 65)),
            arms(150, 0, 150, 0, **legs(8, 10, 8, 10)),
            arms(20, 0, 20, 0),
        ),
        min_intensity=0.55,
    ),
    Move(
        "scoobot",
        (arms(170, 10, 20, -20), arms(90, 0, 20, -20), arms(20, -20, 170, 10), arms(20, -20, 90, 0)),
        min_intensity=0.35,
    ),
    Move("up_lock", (arms(165, 35, 165, 35), arms(165, 35, 165, 35), arms(90, 90, 90, 90), arms(20, -40, 20, -40))),
    Move(
        "pacing",
        (
            arms(40, -90, 40, -90, step=-0.07, **legs(25, 15, 5, 5)),
            arms(40, -90, 40, -90, step=-0.07),
            arms(40, -90, 40, -90, step=0.07, **legs(5, 5, 25, 15)),
            arms(40, -90, 40, -90, step=0.07),
        ),
        min_intensity=0.15,
        weight=1.5,
    ),
    Move(
        "step_point",
        (
            arms(140, 0, 15, -30, step=-0.1, **legs(35, 50, 5, 5)),
            arms(140, 0, 15, -30, step=-0.1),
            arms(15, -30, 140, 0, step=0.1, **legs(5, 5, 35, 50)),
            arms(15, -30, 140, 0, step=0.1),
        ),
        weight=1.5,
    ),
)

# --- anime: light cute waves and hand shapes, hops, side steps, flowing turns ----------
ANIME = (
    Move(
        "wave",
        (arms(150, 30, 150, -30, lean=-12, r_wr=40, l_wr=40), arms(150, -30, 150, 30, lean=12, r_wr=-40, l_wr=-40)),
    ),
    Move(
        "cheeks",
        (
            arms(15, 168, 15, 168, head_tilt=15, **legs(5, 20, 5, 5)),
            arms(15, 168, 15, 168, head_tilt=-15, **legs(5, 5, 5, 20)),
        ),
    ),
    Move(
        "heart",
        (
            arms(165, 55, 165, 55),
            arms(165, 55, 165, 55, lean=8),
            arms(165, 55, 165, 55),
            arms(165, 55, 165, 55, lean=-8),
        ),
    ),
    Move(
        "hops",
        (arms(60, 40, 60, 40, hop=1.0), arms(100, 40, 100, 40), arms(60, 40, 60, 40, hop=1.0), arms(30, 90, 30, 90)),
        min_intensity=0.5,
    ),
    Move(
        "side_steps",
        (
            arms(70, 60, 20, 80, step=-0.1, **legs(25, 10, 5, 5)),
            arms(30, 90, 30, 90, step=-0.05),
            arms(20, 80, 70, 60, step=0.1, **legs(5, 5, 25, 10)),
            arms(30, 90, 30, 90, step=0.05),
        ),
        min_intensity=0.3,
    ),
    Move(
        "turn",
        (
            arms(80, 20, 80, 20, turn=40, head_turn=-20),
            arms(120, 40, 60, 0, turn=10),
            arms(80, 20, 80, 20, turn=-40, head_turn=20),
            arms(60, 0, 120, 40, turn=-10),
        ),
        min_intensity=0.25,
    ),
    Move(
        "point_pose",
        (
            arms(165, 0, 40, -120, head_tilt=10),
            arms(165, 0, 40, -120, head_tilt=10, hop=0.6),
            arms(40, -120, 165, 0, head_tilt=-10),
            arms(40, -120, 165, 0, head_tilt=-10),
        ),
    ),
)

MOVES = {"popping": POPPING, "locking": LOCKING, "anime": ANIME}
STYLES = tuple(MOVES)

# Easing of each beat-to-beat transition: a beta(a, b) distribution function, so the
# body is still exactly at each beat and (with a, b <= 2.4) moving just before and after
# it, a sharp slow-down rather than a plateau. Popping builds up and stops hard on the
# beat (the hit), locking snaps out of the beat and settles into the lock, anime flows.
EASING = {"popping": (2.4, 1.15), "locking": (1.2, 2.6), "anime": (2.0, 2.0)}
# An asymmetric easing moves the minimum of the smoothed speed (where the paper's
# detector puts the dance beat) off the key pose; keys are shifted by this many frames
# (measured with train.evaluation.metrics.dance_beats) so that the slow-down lands on the beat.
KEY_SHIFT = {"popping": -2.5, "locking": 2.0, "anime": 0.25}
# Peak mean joint speed (body heights/s) between two beats at the loudest music: popping
# is controlled, locking big and fast, anime in between.
LOUD_PEAK_SPEED = {"popping": 0.28, "locking": 0.52, "anime": 0.45}
# The groove's own easing: popping's muscle hit snaps in at the very end (a pop), the
# locking bounce drops out of the beat, anime's bob is smooth.
GROOVE_EASING = {"popping": (5.0, 1.15), "locking": (1.25, 2.4), "anime": (2.0, 2.0)}
# Per-style groove added on top of every move, as (parameter, amplitude on even beats).
GROOVE = {
    "popping": (
        ("lean", 5.0),
        ("r_shrug", 0.025),
        ("l_shrug", 0.025),
        ("head_tilt", 6.0),  # the muscle hit
        ("r_elbow", 12.0),
        ("l_elbow", 12.0),
        ("r_knee", 14.0),
        ("l_knee", 14.0),
        ("r_hip", 7.0),
        ("l_hip", 7.0),
    ),
    "locking": (
        ("r_knee", 22.0),
        ("l_knee", 22.0),
        ("r_hip", 12.0),
        ("l_hip", 12.0),  # bounce
        ("r_elbow", 12.0),
        ("l_elbow", 12.0),
        ("r_shrug", 0.015),
        ("l_shrug", 0.015),
    ),
    "anime": (
        ("r_knee", 10.0),
        ("l_knee", 10.0),
        ("r_hip", 4.0),
        ("l_hip", 4.0),
        ("head_tilt", 8.0),
        ("r_wrist", 25.0),
        ("l_wrist", 25.0),
    ),
}
# A key held for a beat (the same key twice in a row) still marks the beat with a small
# accent: popping's hit, locking's wrist flick and shrug (the lock), anime's cute tilt.
HOLD_ACCENT = {
    "popping": (("lean", 6.0), ("head_turn", 18.0), ("r_shrug", 0.02), ("l_shrug", 0.02)),
    "locking": (
        ("r_wrist", 40.0),
        ("l_wrist", -40.0),
        ("head_tilt", 9.0),
        ("r_shrug", 0.03),
        ("l_shrug", 0.03),
        ("r_elbow", 15.0),
        ("l_elbow", 15.0),
    ),
    "anime": (("head_tilt", 12.0), ("r_wrist", 30.0), ("l_wrist", 30.0)),
}
