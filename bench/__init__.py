"""Benchmarks: each ``bench/bench_*.py`` prints one JSON object; ``python -m bench`` runs them all."""
