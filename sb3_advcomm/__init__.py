"""sb3_advcomm: learned and adversarial multi-agent communication on Stable-Baselines3.

Importing the package registers the four grid-world tasks with Gymnasium
(``AdvComm/Coverage-v0``, ``AdvComm/SplitCoverage-v0``, ``AdvComm/PathPlanning-v0``,
``AdvComm/SplitNonShared-v0``).
"""

from pathlib import Path

from sb3_advcomm.callbacks import RoleEvalCallback
from sb3_advcomm.envs import make_vec_env, register_envs
from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.recipes import RECIPES, Recipe

__version__ = (Path(__file__).parent / "version.txt").read_text().strip()

register_envs()

__all__ = ["__version__", "make_vec_env", "register_envs"]
__all__ += ["RECIPES", "AdvCommPolicy", "MultiAgentPPO", "Recipe", "RoleEvalCallback"]
