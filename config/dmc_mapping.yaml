# Parameters of every dmc_mapping node, in the form `ros2 run ... --ros-args --params-file` and
# `dmc-mapping run --params-file` read. Each value is the node's default unless noted.

# scene_classifier_node: BEGIN (owned by the scene-retrieval work)
# scene_classifier_node: END

# memorability_node: BEGIN (owned by the memorability work)
# memorability_node: END

# dmc_mapper_node: BEGIN (owned by the mapper work)
# dmc_mapper_node: END

# localizer_node: BEGIN (owned by the localizer work)
# localizer_node: END
