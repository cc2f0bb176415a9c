"""Runs mbac_dssm.recipes.pixel_pendulum_mbac (installed: python -m mbac_dssm.recipes.pixel_pendulum_mbac)."""
from mbac_dssm.recipes.pixel_pendulum_mbac import cli

if __name__ == "__main__":
    cli()
