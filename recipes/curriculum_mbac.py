"""Runs mbac_dssm.recipes.curriculum_mbac (installed: python -m mbac_dssm.recipes.curriculum_mbac)."""
from mbac_dssm.recipes.curriculum_mbac import cli

if __name__ == "__main__":
    cli()
