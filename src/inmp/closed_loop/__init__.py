"""Closed-loop driving benchmark (paper §4.3): any planner in the reactive embedded world."""
