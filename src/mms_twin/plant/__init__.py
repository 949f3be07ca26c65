"""Plants: the MuJoCo gear-train twin and the lumped model of METHOD.md §1, one interface."""
