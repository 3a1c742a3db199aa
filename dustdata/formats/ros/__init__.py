"""ROS messages and bags: typestores, wire headers, PointCloud2 layouts, fast bag reading, bag writing."""
