"""The one record of an episode: how it started, how it ended, and what was logged on the way.

`qnav eval` fills the outcome, the step count and the path cost (and, when asked, the lattice and exact optima
of the same episode); the SITL vehicle and the perception component also keep the trajectory, the ball tracks,
the goal changes and the events of the episodes they serve (their summary JSON). Outcomes are spelled as
:attr:`qnav.core.model.Outcome.label` gives them ("goal", "ball", …; the sim's summaries also "collision" with
the obstacle in ``outcome_detail``).
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class EpisodeRecord:
    """One episode (positions in map px)."""

    start: list[float]
    goal: list[float]
    seed: int = 0
    """The world seed of the episode (`qnav eval`: episode i of a run uses seed + i)."""
    outcome: str = "running"
    outcome_detail: str = ""
    steps: int = 0
    cost: float = 0.0
    """Length of the path walked, px."""
    lattice_cost: float | None = None
    """The best 8-action lattice path of the same episode (balls at t = 0), when compared."""
    edge_cost: float | None = None
    """With the exact comparison: the path's length until it first enters the goal ball."""
    exact_cost: float | None = None
    """With the exact comparison: the exact shortest path into the goal ball."""
    index: int = 0
    """The sim's episode counter (a sim serves one episode after another)."""
    world_episode: int = 0
    """Which episode of the world's stream it is."""
    trajectory: list[list[float]] = field(default_factory=list)
    """The sim's log: [step, time_boot_ms, x, y] per step."""
    obstacles: list[list[list[float]]] = field(default_factory=list)
    """The sim's log: every ball's centre per step."""
    goals: list[list[float]] = field(default_factory=list)
    """The sim's log: [step, x, y] per goal (changes included)."""
    events: list[list] = field(default_factory=list)
    """The sim's log: [step, time_boot_ms, kind, detail] per event."""

    def evaluation(self) -> dict:
        """What `qnav eval --episodes-json` writes of the episode."""
        keys = ("seed", "outcome", "steps", "cost", "start", "goal", "lattice_cost", "edge_cost", "exact_cost")
        return {k: getattr(self, k) for k in keys}

    def as_dict(self, n_balls: int) -> dict:
        """What the sim's summary JSON writes of the episode."""
        tracks = [{"id": j, "track": [row[j] for row in self.obstacles]} for j in range(n_balls)]
        return {
            "index": self.index,
            "world_episode": self.world_episode,
            "start": self.start,
            "goal": self.goal,
            "steps": max(0, len(self.trajectory) - 1),
            "outcome": self.outcome,
            "outcome_detail": self.outcome_detail,
            "trajectory": self.trajectory,
            "obstacle_tracks": tracks,
            "goals": self.goals,
            "events": self.events,
        }
