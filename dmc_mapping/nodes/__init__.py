"""The four ROS 2 nodes; each module holds one ``Node`` subclass and a ``main()``."""
