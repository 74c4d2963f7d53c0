"""Evaluation: the split runner (`runner.evaluate_split`, result tables) and 3DMatch's official recall."""
