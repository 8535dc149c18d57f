"""The embedded world: highway-env traffic, walkers, expert, 6-camera renderer and HD map."""
