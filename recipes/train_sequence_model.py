"""Runs mbac_dssm.recipes.train_sequence_model (installed: python -m mbac_dssm.recipes.train_sequence_model)."""
from mbac_dssm.recipes.train_sequence_model import cli

if __name__ == "__main__":
    cli()
