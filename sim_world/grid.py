"""Actions and their effects on `(row, col)` coordinates ("up" is `row - 1`)."""

import numpy as np

ACTION_NAMES = ("stay", "up", "down", "left", "right")
NUM_ACTIONS = len(ACTION_NAMES)
STAY = 0

# Index matches the action number of the DHC spec and of upstream checkpoints' Q outputs.
ACTION_DELTAS = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)


def action_name(action: int) -> str:
    """Readable name of an action index (`"?7"` for an index outside 0..4)."""
    if 0 <= action < NUM_ACTIONS:
        return ACTION_NAMES[action]
    return f"?{action}"
