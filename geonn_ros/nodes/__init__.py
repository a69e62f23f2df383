"""rclpy nodes: thin shells over the math core (leader, agent, plant, recorder)."""
