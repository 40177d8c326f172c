"""The shipped policy as package data: ``policy.onnx`` and its model card ``policy.md``.

Installed as ``ffsm.models`` (``importlib.resources.files("ffsm.models") / "policy.onnx"``); the commands find it
through :func:`runtime.resolve_model`. No code lives here.
"""
