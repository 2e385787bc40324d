"""CBF safety filters of the paper (Sec. IV) and the policy registry."""
