"""The recipes: runnable experiments, each a config and a short ``main`` that reads like the
thesis' algorithm. Run them as ``python -m mbac_dssm.recipes.<name>``, through the console
scripts of the install (``mbac-pixel-pendulum``, ...), or as ``python recipes/<name>.py`` from a
clone."""
