"""MODIP's Hydra configuration, shipped inside the wheel as ``torchrl_modip.configs``.

The YAML files are package data; ``python -m torchrl_modip.train`` composes them with Hydra's
``pkg://torchrl_modip.configs`` source, so an installed package trains without the repository.
"""
