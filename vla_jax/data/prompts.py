"""The prompt's wording: the paper's tacit form, or an explicit one that names the target cube.

The paper's prompts leave the target to the collaborator's body language ("pick up the cube the
person is pointing at"), and the recordings carry that wording. `"explicit"` replaces it, where
the loader reads an episode, by a prompt that names the cube (the paper's own example, "pick up
the red cube"). Training tacit against explicit, with and without FiLM, measures what language
carries against what the gesture carries. Nothing is re-recorded: the explicit wording is a
function of the episode's task and target cube.
"""

from __future__ import annotations

PROMPT_WORDINGS = ("tacit", "explicit")
CUBE_COLOURS = ("red", "blue")  # by target cube index (0 red, 1 blue)
EXPLICIT_PROMPTS = {"pick": "pick up the {} cube", "pass": "pass the {} cube to the person"}


def worded_prompt(wording: str, recorded: str, task: str, target_cube: int, where: str) -> str:
    """The prompt an episode is trained with: `recorded` (tacit) or the explicit wording.

    `where` names the episode in errors (its dataset and trajectory)."""
    if wording not in PROMPT_WORDINGS:
        raise ValueError(f"prompt wording: got {wording!r}; expected one of {PROMPT_WORDINGS}")
    if wording == "tacit":
        return recorded
    if task not in EXPLICIT_PROMPTS:
        raise ValueError(f"{where}: field 'task': {task!r} has no explicit wording; expected one of "
                         f"{sorted(EXPLICIT_PROMPTS)}")
    if not 0 <= target_cube < len(CUBE_COLOURS):
        raise ValueError(f"{where}: field 'target_cube': {target_cube}; the explicit wording needs "
                         "0 (red) or 1 (blue)")
    return EXPLICIT_PROMPTS[task].format(CUBE_COLOURS[target_cube])
