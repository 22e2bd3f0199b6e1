# Oracle calls on Ray actors (pip install '.[ray]'). address: null starts a local Ray with
# n_workers CPUs; `auto` or `ray://host:10001` joins an existing cluster.
name: ray
address: null
n_workers: null
