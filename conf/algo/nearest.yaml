# Look-up table: execute the initial plan with the nearest condition, open loop.
name: nearest
