"""The old name of :mod:`mbac_dssm.recipes.train_mbac`, which runs every task (``--env``), not
only the pixel pendulum; kept while users move (``python -m mbac_dssm.recipes.pixel_pendulum_mbac``,
``mbac-pixel-pendulum``)."""
from mbac_dssm.recipes.train_mbac import (Config, Progress, Resume, cli, finish,  # noqa: F401
                                          main, start)

if __name__ == "__main__":
    cli()
