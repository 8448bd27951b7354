"""Analysis of recordings: metrics, figures and the stability report (no ROS)."""
