import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    yield


@pytest.fixture
def die_at_second_save(monkeypatch):
    """``arm(module)``: the module's ``save_checkpoint`` writes the first checkpoint, then the
    second save raises ``KeyboardInterrupt`` (a run killed with its first checkpoint on disk);
    ``monkeypatch.undo()`` restores it."""
    def arm(module):
        real_save, saves = module.save_checkpoint, []

        def save_then_die_at_the_second(payload, path):
            if saves:
                raise KeyboardInterrupt
            saves.append(real_save(payload, path))

        monkeypatch.setattr(module, "save_checkpoint", save_then_die_at_the_second)
    return arm
