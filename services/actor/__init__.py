"""The actor service: runs episodes with numpy policies and sends transitions and episode reports."""
