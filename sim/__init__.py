"""MuJoCo stand-in for the cell: arm, wrist RGB-D camera, table, parts, and the data tiers."""
