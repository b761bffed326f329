"""A training run, whatever it trains: the loop's scaffold (seeding, schedules, periodic
checkpoints and weights, stopping on a signal or a time budget), checkpoints, the CSV log, one
process or many (torchrun), and recipes (a whole multi-stage configuration in one TOML file).
It knows no model and no data set."""
