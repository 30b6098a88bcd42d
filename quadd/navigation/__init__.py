"""Navigation between estimation and control: goals → paths on the map → setpoints."""
