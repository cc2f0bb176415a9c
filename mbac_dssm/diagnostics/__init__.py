"""Diagnostics of a trained run: what a run's checkpoint, its replay and the episodes it plays say
about why it earns what it earns. One module a diagnostic, each with ``main(argv=None)`` and its
command line in its docstring; ``python -m mbac_dssm.diagnostics`` lists them and
``python -m mbac_dssm.diagnostics NAME --help`` tells one. They call the package's parts (the
evaluation's episodes, the imagined env, the metrics) rather than loops of their own, so what they
inspect is what the run does; the figures they printed stand in ``docs/results.md``. (What
measures speed against an alternative is in ``benchmarks/``.)
"""

NAMES = ("action_gain_fit", "balance_support", "catch_precision", "critic_values", "fusion_weight",
         "imagination_support", "latent_probe", "policy_bands", "reward_fit",
         "swingup_reference", "transfer_alignment", "warmup_alignment")
"""the diagnostics, one module of this package each"""
