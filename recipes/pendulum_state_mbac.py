"""Runs mbac_dssm.recipes.pendulum_state_mbac (installed: python -m mbac_dssm.recipes.pendulum_state_mbac)."""
from mbac_dssm.recipes.pendulum_state_mbac import cli

if __name__ == "__main__":
    cli()
