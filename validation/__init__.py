"""Closed-loop validation: the deployed controller drives the plant, step by step.

* :mod:`validation.harness` — the batched closed loop and how a run is judged;
* :mod:`validation.scenarios` — ``paper``, ``montecarlo``, ``random`` and their criteria;
* :mod:`validation.noise` — measurement errors (uniform, Gaussian, bias, dropouts, outliers);
* :mod:`validation.pipeline` — the runtime's controller (estimator + policy + safety
  filter) as the loop's controller, the baselines dressed as its policy, the controller names;
* :mod:`validation.baselines` — ``gjm-dls`` and ``apf-greedy``;
* :mod:`validation.plants` — the NumPy plant and the FMU plant (fmpy);
* :mod:`validation.http_client` — the same loop over the service's sessions API;
* :mod:`validation.report`, :mod:`validation.plots` — JSON report, tables, PNG figures;
* :mod:`validation.view` — one run replayed into a self-contained 3-D page or MuJoCo's viewer;
* :mod:`validation.campaign`, :mod:`validation.cli` — ``ffsm validate`` and ``ffsm demo``;
* :mod:`validation.dispersion` — the dispersed Monte Carlo's per-run starts, targets and base;
* :mod:`validation.distributed` — a campaign as shards of Ray tasks (``ffsm validate --ray``).
"""
