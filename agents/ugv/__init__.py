"""UGV planning: RRT paths, particle-filter beliefs, Algorithm 1."""
