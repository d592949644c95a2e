"""cosim controllers in Python.

``serve(name, build)`` makes a controller process of a law: ``build(model, params)`` returns
``compute(step, t, q, qd)``, which returns the joint torques (or a ``Command``). See
docs/controllers.md and ``examples/joint_pd.py``.
"""

from .link import ControllerLink, Interrupted, LinkError, PeerGone, Timeout
from .model import Joint, Model, ModelError, fnv1a64
from .runtime import Command, ControllerError, Runtime, State, run, step_time
from .serve import ParamError, Params, load_model, serve

__all__ = [
    "Command", "ControllerError", "ControllerLink", "Interrupted", "Joint", "LinkError",
    "Model", "ModelError", "ParamError", "Params", "PeerGone", "Runtime", "State", "Timeout",
    "fnv1a64", "load_model", "run", "serve", "step_time",
]
