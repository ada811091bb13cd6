"""Human -> robot retargeting: one task definition, two IK backends (mink, placo), ground, metrics.

Public API::

    from crossbfm.retarget import retarget_clip, IKSettings, GroundSettings
    result = retarget_clip(human_motion, compile_robot("g1"), backend="mink")
    result.motion    # crossbfm.datasets.robot_motion.RobotMotion on the human timeline
    result.metrics   # quality metrics (crossbfm.retarget.metrics)

Heavy libraries (mujoco, mink, placo) load when a backend is built, not on import.
"""

import lazy_loader

__getattr__, __dir__, __all__ = lazy_loader.attach(
    __name__,
    submod_attrs={
        "base": ["IKSettings"],
        "ground": ["GroundSettings"],
        "retargeter": ["BACKENDS", "RetargetResult", "retarget_clip"],
    },
)
