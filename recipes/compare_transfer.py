"""Runs mbac_dssm.recipes.compare_transfer (installed: python -m mbac_dssm.recipes.compare_transfer)."""
from mbac_dssm.recipes.compare_transfer import cli

if __name__ == "__main__":
    cli()
