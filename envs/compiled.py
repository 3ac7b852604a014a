"""Which cars' substeps run compiled (envs/fast_substeps.py): Pure Pursuit on the kinematic or the single-track
model, unless `PWL_JIT=0` is in the environment. numba is imported only when one does."""
from __future__ import annotations

import os

from controllers.pure_pursuit import PurePursuit
from envs.single_track import SingleTrackModel
from envs.vehicle import BicycleModel


def compiled_substeps(controller, model, steps: int):
    """`steps` compiled substeps of `controller` on `model` (`PurePursuitSubsteps`, `SingleTrackSubsteps`), or
    None where the Python classes run them."""
    if (os.environ.get("PWL_JIT", "1") == "0" or type(controller) is not PurePursuit
            or type(model) not in (BicycleModel, SingleTrackModel)):
        return None
    from envs import fast_substeps

    kind = fast_substeps.PurePursuitSubsteps if type(model) is BicycleModel else fast_substeps.SingleTrackSubsteps
    return kind(controller, model, steps)
