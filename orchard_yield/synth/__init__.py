"""Labeled synthetic orchards (issue 3)."""
