# Online trajectory optimization: call the oracle from x0 for every test task.
name: trajopt
