"""The shipped scenario and daemon configs, installed as the data package ``mavguide.configs``."""
