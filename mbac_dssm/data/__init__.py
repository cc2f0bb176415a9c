"""Random-action sequence datasets on disk (thesis §4.1.2) and ``[B, T]`` window loaders.

>>> from mbac_dssm.data import collect_dataset
>>> ds = collect_dataset("pendulum-state", episodes=10, steps=50, out=tmp)   # doctest: +SKIP
>>> ds.loader("train", batch_size=8, seq_len=20).sample().shape
torch.Size([8, 20])
"""
from mbac_dssm.data.collect import collect_dataset, episode_to_steps
from mbac_dssm.data.dataset import (SequenceDataset, SequenceLoader, TRAJ_KEY, obs_key_for,
                                    open_buffer)
from mbac_dssm.data.memmap import DataError, read_memmap_tree
from mbac_dssm.data.replay import dump_replay, load_replay, make_replay_buffer, replay_loader
from mbac_dssm.data.show import show_dataset

__all__ = ["collect_dataset", "episode_to_steps", "SequenceDataset", "SequenceLoader",
           "TRAJ_KEY", "obs_key_for", "open_buffer", "show_dataset", "make_replay_buffer",
           "replay_loader", "dump_replay", "load_replay", "DataError", "read_memmap_tree"]
