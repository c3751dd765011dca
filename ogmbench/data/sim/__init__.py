"""The built-in simulated world: scenes written as real nuScenes and Waymo files."""
