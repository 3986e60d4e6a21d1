# The embedded default: CPU-friendly, generated in about a minute on 2 cores.
name: demo
episodes_per_class: 8
image_width: 640
image_height: 360
move_s: [4.0, 6.0]
