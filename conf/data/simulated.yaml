# The simulated NICOL-like recordings (python -m fillsense.simulate). For your own robot, copy
# this file to conf/data/<robot>.yaml and change the topics and fields: this mapping is the
# interface between your bags and fillsense.
_target_: fillsense.data.FillDataModule.from_config
dataset_dir: data/simulated/demo        # recordings/, manifest.csv, annotations.json
cache_dir: data/cache
modalities: [vision, tactile, proprio]  # the senses of streams that are ingested and served
class_names: [bottle_empty, bottle_half, bottle_full, spam_empty, spam_full, can_empty, can_full]

# Each sense by name (a lowercase identifier; the paper's three here) and type: image (a camera
# topic, cropped around the container and resized; a CNN) or vector (numbers from one or more
# topics, concatenated; an MLP). Add a sense here, select it in modalities.
streams:
  vision:
    type: image
    topic: /head_camera/color/image_raw/compressed   # CompressedImage (jpeg/png) or Image
    every_nth: 10                                     # of the camera stream, as in the paper
    # Where the container is on each frame: the crop is the square around this box
    # (preprocess.margin wider), resized. source picks one of the sections below (one
    # override: data.streams.vision.box.source=tf); docs/bags.md#the-containers-box
    box:
      source: annotations      # annotations | tf | detections | fixed
      annotations:             # COCO boxes drawn on the frames (fillsense.export_frames, CVAT)
        file: annotations.json #   in dataset_dir
        tolerance_ms: 400.0    #   offline: interpolated between annotated frames this close
      tf:                      # the robot's kinematics: a box around the hand, projected
        tf_topic: /tf
        tf_static_topic: /tf_static
        camera_info: /head_camera/color/camera_info   # its distortion_model projects the box
        hand_frame: right_hand                        # z out of the palm, x wrist to knuckles
        camera_frame: head_camera_color_optical_frame
        # The box in the hand frame (metres), one for the dataset, never per class (a
        # container's size is part of its class: a box per class would leak the label): the
        # smallest that holds every container of conf/simulate.yaml whole at every grasp the
        # simulator draws. Side grasps (bottles, cans; y = the container's axis) put the axis
        # r + 1.5 cm out of the palm, the palm at 0.3-0.6 of the height: x +-4.25 cm (can_large),
        # y -16.8 (bottle_1l0 gripped at 0.6) to +19.6 cm (at 0.3), z 1.5 to 10 cm; the top
        # grasp (spam) 2 cm above the lid: z 2 to 12 cm, x +-3, y +-5.75 cm. The crop's margin,
        # not this box, leaves room for the robot's errors (calibration, encoders, latency,
        # the grasp's offset: conf/simulate.yaml robot_frames.errors).
        offset: [0.0, 0.014, 0.0675]
        size: [0.085, 0.364, 0.105]
      detections:              # a detector's vision_msgs/Detection2DArray
        topic: /detections
        class_id: null         #   the detection of this class with the highest score; null: any
        hold_ms: 0.0           #   a frame without one: the last box at most this old; 0: dropped
      fixed:                   # one box for every frame, [x, y, w, h] full-frame pixels; with
        box: null              #   source annotations, predict's box for a bag without any
  tactile:
    type: vector
    sources:
      - topic: /right/AllSensors
        array: data          # sensor_pkg/msg/AllSensors: entries matched by id, not position
        key: id
        keys: [0, 1, 2, 3, 4]
        fields: [fx, fy, fz]
  proprio:
    type: vector
    sources:
      - topic: /right/open_manipulator_p/joint_states
        names: [r_joint1, r_joint2, r_joint3, r_joint4, r_joint5, r_joint6, r_joint7, r_joint8,
                r_thumb_1, r_thumb_2, r_thumb_3, r_index_1, r_index_2, r_index_3,
                r_middle_1, r_middle_2, r_middle_3, r_ring_1, r_ring_2, r_ring_3,
                r_little_1, r_little_2, r_little_3]
        fields: [position, velocity, effort]

time_base: header          # header (header.stamp, acquisition) | log (the bag's log time)

held:                      # drop what happens while the container is not held
  method: force            # force | manifest (held_start_ns/held_end_ns) | none
  modality: tactile        # force: the vector sense (its first source) whose magnitude says "held"
  baseline_s: 0.25         # force: the first and last seconds (hand open) give each channel's
                           #   zero, linear in between: slow sensor drift cancels
  on_threshold: 150.0      # force: magnitude above which contact starts (data units)
  off_threshold: 100.0     # force: ... and below which it ends (hysteresis)
  min_duration_s: 0.5      # force: shorter contacts are ignored
  smooth_s: 0.1            # force: moving mean before the threshold (sensor noise)

sync:
  lead: vision             # the sense the others are matched to; null: the (first) camera, else
                           #   the lowest-rate vector sense
  slop_ms: 40.0            # a lead sample without a partner this close is dropped
  window_ms: 0.0           # > 0: average each partner over +-window_ms

preprocess:
  image_size: 64           # the paper uses 256; 64 trains ~30x faster on a CPU
  margin: 0.15             # square crop around the box, this much wider on each side
  invert: true             # colour inversion, as in the paper

split:
  # recording: whole lifts held out, stratified by class (the default); sample: the paper's
  # random 80:20 over samples; group: whole groups of a manifest column held out (group:
  # instance holds out containers never seen in training; data/splits.py)
  method: recording
  val_fraction: 0.2        # the held-out share (without folds)
  group: null              # method=group: the manifest column (instance, container, session, ...)
  # k-fold cross-validation over the method's units: folds: k, and fold: i picks the validation
  # fold (each unit held out once over fold=0..k-1; sweep it like a seed: data.split.fold=range(0,k))
  folds: null
  fold: 0
  # the seed that deals the k folds (not the run seed): fold i holds out the same units for
  # every seed, which changes the nets only (the run seed still deals val_fraction's holdout,
  # and the inner selection and stacking folds)
  fold_seed: 0
seed: ${oc.select:seed,0}
# false: the offline rules above, which may look ahead in a recording (the held phase's zero
# from its first and last baseline_s, a centred moving mean, partners matched closest-first
# over the whole recording, annotated boxes interpolated up to tolerance_ms ahead, tf between
# the transforms around a frame). true: the rules a live robot applies one message at a time
# (fillsense.stream): the zero from the first baseline_s alone, a trailing mean, a contact held
# once it has lasted min_duration_s, each lead sample in time order takes the nearest free
# partner within slop_ms, only a frame's own annotated box, tf stamped at most slop_ms after
# the frame; sync.window_ms must be 0 (docs/deploy.md)
causal: false

ingest_workers: 2
on_bad_recording: fail     # a recording that cannot be read (corrupt, cut before its first chunk):
                           #   fail lists every bad one in one error; skip leaves them out with a
                           #   warning (listed in meta.json and the report). A truncated MCAP is not
                           #   bad: its valid prefix is read, the lost tail counted in meta.json.
batch_size: 32
num_workers: 0
pin_memory: false
device_cache: "off"        # auto | on | off: keep the cached arrays (uint8 images, float vectors) on the
                           #   training device and draw and normalise batches there (the same batches
                           #   as the loader's); auto: on a GPU when they fit, else the host loader
device_cache_fraction: 0.5 # auto: at most this share of the device's free memory
device_cache_accelerator: ${oc.select:trainer.accelerator,cpu}   # the trainer's: where it goes
