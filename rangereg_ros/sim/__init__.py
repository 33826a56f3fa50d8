"""The ray-casting range-sensor simulator (scenes, sensors, sensor motion, sequences)."""
