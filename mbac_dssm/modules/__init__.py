"""Networks: the multi-level fusion DVBF world model and its parts (and the agent's networks)."""
from mbac_dssm.modules.world_model import (PSI_MODULES, ELBOTerms, FilterOutput, MultiLevelDVBF,
                                           WorldModelConfig)

__all__ = ["PSI_MODULES", "ELBOTerms", "FilterOutput", "MultiLevelDVBF", "WorldModelConfig"]
