"""The deployable policy runtime: ONNX policy, state estimator, safety filter, controller.

Imports numpy, onnxruntime and the plant's kinematics, collision, barrier and observation modules
only (the path planner, :mod:`runtime.planner`, also the plant's batched engine; never torch,
training or gymnasium)::

    from runtime import Controller, Policy, resolve_model
    model = resolve_model()                   # --model / FFSM_MODEL_PATH, ./models/policy.onnx, the shipped model
    controller = Controller(Policy(model.path))
    result = controller.act(state)            # stateless
    session = controller.session(state)       # stateful, with the estimator
    result = session.step(joint_angles=measured)
"""

from runtime.config import RuntimeConfig
from runtime.controller import Controller, ControlResult, ControlSession
from runtime.estimator import Estimate, StateEstimator
from runtime.model_file import ModelFile, resolve_model
from runtime.policy import Policy, PolicyLike, PolicyLoadError, TargetDomain, TargetOutsideDomain
from runtime.safety import SafetyFilter, SafetyReport

__all__ = [
    "Controller", "ControlResult", "ControlSession", "Estimate", "ModelFile", "Policy",
    "PolicyLike", "PolicyLoadError", "RuntimeConfig", "SafetyFilter", "SafetyReport", "StateEstimator",
    "TargetDomain", "TargetOutsideDomain", "resolve_model",
]
