"""The shipped policies as package data: ``policy.onnx`` (any target of the reach domain, the default),
``policy_paper_target.onnx`` (the paper's target only) and their model card ``policy.md``; the path
ranker ``path_ranker.onnx``.

Installed as ``ffsm.models`` (``importlib.resources.files("ffsm.models") / "policy.onnx"``); the commands find it
through :func:`runtime.resolve_model`. No code lives here.
"""
