"""robot_app: teach a PR2 arm contact-rich skills with asynchronous model-based RL."""

__version__ = "0.1.0"
