"""The controller node: the only module of this package that imports rclpy or message types."""
