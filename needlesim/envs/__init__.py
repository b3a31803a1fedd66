"""Gymnasium environments for controller experiments (added by a later issue)."""
