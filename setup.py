"""Install script for sb3_advcomm.

torch is deliberately unpinned: install the build that suits your machine first
(the Makefile installs ``torch==2.13.0``, a CPU wheel), then this package.
"""

from pathlib import Path

from setuptools import find_packages, setup

version = (Path(__file__).parent / "sb3_advcomm" / "version.txt").read_text().strip()

# The RL Zoo face (python -m zoo.train / zoo.enjoy / zoo.record_video): rl_zoo3 uses requests,
# pandas, tensorboard and moviepy at run time without declaring them; psycopg2-binary lets
# Optuna studies live in PostgreSQL; scikit-learn scores the message interpreter (python -m zoo.interpret).
ZOO = [
    "rl_zoo3>=2.9,<3",
    "optuna>=4",
    "requests",
    "pandas",
    "tensorboard",
    "moviepy",
    "psycopg2-binary",
    "scikit-learn>=1.3",
]

# Bring-your-own-env (sb3_advcomm.wrappers, docs/wrappers.md): PettingZoo envs, MPE2's tasks and VMAS
# (vmas pulls torch: install torch first, as the Makefile does).
ENVS = ["pettingzoo>=1.24", "mpe2>=1.1", "vmas>=1.5"]

# Multi-seed experiment tooling: rliable's interquartile mean, bootstrap intervals and probability of
# improvement across seeds (scripts/seed_statistics.py, used by scripts/collect_results.py); no torch.
EXPERIMENTS = ["rliable>=1.2"]

# A grid of pipelines on Ray (python -m zoo.grid): ray's core only (ray[rllib] pins another gymnasium).
GRID = ["ray>=2.9"]

setup(
    name="sb3_advcomm",
    version=version,
    description=(
        "Learned and adversarial multi-agent communication (Blumenkamp & Prorok, CoRL 2020) "
        "as a Stable-Baselines3 extension."
    ),
    long_description=(Path(__file__).parent / "README.md").read_text(),
    long_description_content_type="text/markdown",
    packages=find_packages(include=["sb3_advcomm", "sb3_advcomm.*"]),
    package_data={"sb3_advcomm": ["version.txt", "py.typed"]},
    python_requires=">=3.10",
    install_requires=[
        "numpy>=1.24,<3",
        "gymnasium>=0.29.1,<2",
        "stable-baselines3>=2.3,<3",
        "torch>=2.3",
        "matplotlib>=3.6",
        "pillow>=9",
        "tqdm",
        "rich",
    ],
    extras_require={
        "test": [
            "pytest>=7",
            "hypothesis>=6",
            "ruff>=0.5",
            *ZOO,
            *ENVS,
            *EXPERIMENTS,
            *GRID,
        ],
        "pettingzoo": ["pettingzoo>=1.24"],
        "envs": ENVS,
        "zoo": ZOO,
        "experiments": EXPERIMENTS,
        "grid": GRID,
    },
    license="MIT",
)
