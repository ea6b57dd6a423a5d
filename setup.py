from setuptools import find_packages, setup

setup(
    name="torchrl_modip",
    version="0.1.0",
    description="MODIP: model-based optimization for diffusion policies, built on TorchRL",
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    # configs/ stays at the repository's top level and ships as the package torchrl_modip.configs
    # (its YAML as package data): the installed trainer composes it with Hydra's pkg:// source.
    packages=[*find_packages(include=["torchrl_modip*"]), "torchrl_modip.configs"],
    package_dir={"torchrl_modip.configs": "configs"},
    package_data={"torchrl_modip.configs": ["*.yaml", "*/*.yaml"]},
    include_package_data=True,
    python_requires=">=3.10",
    install_requires=[
        "torch>=2.13,<2.15",
        "torchrl>=0.14.1,<0.15",
        "tensordict>=0.14.3,<0.15",
        "gymnasium[mujoco]>=1.4,<1.5",
        "mujoco>=3.9,<3.10",  # 3.10+ breaks robosuite, 3.12+ breaks FrankaKitchen
        "gymnasium-robotics>=1.4.2,<1.5",
        "minari[hdf5,create,hf]>=0.5.4,<0.6",
        "hydra-core>=1.3.8,<1.4",
        "robosuite>=1.5.1,<1.6",
        "mink>=1.2,<1.3",
        "h5py>=3.8",
        "numpy>=1.26",
        "scipy>=1.11",  # scripted Lift demonstrator's rotations
        "omegaconf>=2.3,<2.4",  # Hydra's config objects, read directly
        "tqdm>=4.60",
        "matplotlib>=3.7",
        "PyYAML>=6.0",
    ],
    entry_points={"console_scripts": ["torchrl-modip-train = torchrl_modip.train:main"]},
    extras_require={
        "test": ["pytest>=8", "pytest-timeout>=2.3", "ruff>=0.6"],
        # TorchRL's TensorboardLogger, MLFlowLogger (SQLite store) and WandbLogger (offline ok)
        "loggers": ["tensorboard>=2.20,<3", "mlflow>=3.10,<4", "wandb>=0.31,<0.32"],
        # online.collector=ray: TorchRL's RayCollector (ray 2.61.0 measured with torch 2.13.0)
        "ray": ["ray==2.61.0"],
    },
)
