# Algorithm 1 with its coverage loop.
name: toil
max_passes: 5       # passes over the training tasks; a warning when hit
coverage: sequential   # sequential: the paper's loop; batched: first uncovered state of every task per pass, solved concurrently
