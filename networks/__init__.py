"""Learnable parts: delta-rule operators, backbones, estimator, actor and critic."""
