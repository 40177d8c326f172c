"""The HTTP service: FastAPI app over the runtime (``ffsm serve``; ``python -m service`` in the image).

Imports runtime, fastapi, pydantic and uvicorn; never torch, training or gymnasium.
"""
