"""The operator's browser console (`caliper-cell run --console`, `sim --console`): the live camera,
the last decision with every recognition drawn, the state machine, the cycle table and faults,
and the controls (start, pause, resume, stop, recovery done) as events the transition table
allows or refuses. `server.Console` wires it: the web server and all its work run in the console's
own process (process.py), the cell's process holds only the link (link.py) and the controls
(controls.py); nothing here is imported by the cell without it.
"""
