"""The evaluation layer: validation episodes and bootstrap intervals, exact scores (dynamic
programming, closed forms) and the fixed-policy optimum (docs/math.md §6)."""
