"""Pure avoidance decisions: closest approach, velocity choice, sector maps. No I/O."""
