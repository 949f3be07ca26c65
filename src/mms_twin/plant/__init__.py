"""Plants: the MuJoCo gear-train twin and the lumped model of docs/method.md §1, one interface."""
