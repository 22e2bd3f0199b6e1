# No recording (the default): nothing is logged anywhere, the per-step path is untouched.
name: none
