"""MuJoCo sim of the paper's three tasks (towel folding, book insertion, Hanoi ring placement)."""
