# The fillsense classifier node (examples/ros2_node.py) with every parameter it declares, at
# its default. In a sourced ROS 2 workspace, with fillsense installed in the python3 on PATH:
#   ros2 launch examples/fillsense.launch.yaml model:=outputs/export/tactile
# A replay: use_sim_time:=true, with `ros2 bag play --clock BAG` beside it. The sensor topics
# keep the data config's names; remap them under the node (remap: [{from: ..., to: ...}]).
launch:
  - arg: {name: model, description: "an export folder (python -m fillsense.export) or a run"}
  - arg: {name: use_sim_time, default: "false"}
  - arg: {name: verdict_topic, default: /fillsense/verdict}
  - arg: {name: verdict_format, default: classification}
  - arg: {name: box_source, default: "''"}
  - arg: {name: annotations, default: "''"}
  - arg: {name: recording, default: live}
  - arg: {name: timeout_s, default: "0.0"}
  - node:
      exec: python3
      args: $(dirname)/ros2_node.py
      name: fillsense_classifier
      output: screen
      param:
        - {name: model, value: $(var model)}
        - {name: use_sim_time, value: $(var use_sim_time)}
        - {name: verdict_topic, value: $(var verdict_topic)}
        - {name: verdict_format, value: $(var verdict_format)}
        - {name: box_source, value: $(var box_source)}
        - {name: annotations, value: $(var annotations)}
        - {name: recording, value: $(var recording)}
        - {name: fixed_box, value: [0.0, 0.0, 0.0, 0.0]}
        - {name: qos_depth, value: 10}
        - {name: qos_reliability, value: best_effort}
        - {name: timeout_s, value: $(var timeout_s)}
