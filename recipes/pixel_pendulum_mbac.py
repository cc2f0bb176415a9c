"""The old name of recipes/train_mbac.py (it runs every task), kept while users move."""
from mbac_dssm.recipes.train_mbac import cli

if __name__ == "__main__":
    cli()
