"""The viewer: everything on the bus, logged to Rerun, with running RMSE against truth."""
