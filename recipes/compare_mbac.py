"""Runs mbac_dssm.recipes.compare_mbac (installed: python -m mbac_dssm.recipes.compare_mbac)."""
from mbac_dssm.recipes.compare_mbac import cli

if __name__ == "__main__":
    cli()
