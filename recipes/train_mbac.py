"""Runs mbac_dssm.recipes.train_mbac (installed: python -m mbac_dssm.recipes.train_mbac)."""
from mbac_dssm.recipes.train_mbac import cli

if __name__ == "__main__":
    cli()
