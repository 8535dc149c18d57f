"""conf/data/synthetic_tiny.yaml's image size, BEV grid and window as plain values (for tests
that build data objects without composing a config); test_config checks they agree."""

IMAGE_SIZE = [32, 88]
GRID = {"x_min": -24.0, "x_max": 24.0, "y_min": -24.0, "y_max": 24.0, "res": 1.5}
WINDOW = {
    "past": 5,
    "future": 8,
    "stride": 1,
    "max_agents": 8,
    "route_points": 20,
    "route_spacing": 3.0,
    "route_branches": 3,
    "agent_margin": 2.0,
}
