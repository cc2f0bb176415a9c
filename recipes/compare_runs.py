"""Runs mbac_dssm.recipes.compare_runs (installed: python -m mbac_dssm.recipes.compare_runs)."""
from mbac_dssm.recipes.compare_runs import cli

if __name__ == "__main__":
    cli()
