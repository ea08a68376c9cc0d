"""Plant models: machine (dq), converter (averaged), DC bus and loads."""
