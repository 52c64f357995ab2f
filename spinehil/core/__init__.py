"""Foundations of spinehil: errors, units, parameter files, measured-data channels, atomic files and
spatial math. A leaf: nothing here imports any other part of the project, so vertebra_model,
platform_ctrl and the application all build on it."""
