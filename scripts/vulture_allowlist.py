"""Names vulture (`make lint`, `make test`) would call unused, used where it cannot see.

Each is used by a framework or by name at run time; anything else it reports is dead code:
delete it. Keep this list short.
"""

# pytest: a module's marks, fixtures requested by argument name, hooks called by name
pytestmark
running_loop
pytest_collection_modifyitems
pytest_runtest_protocol
nextitem

# context managers: the parameters of __exit__ are the protocol's
exc

# rerun-sdk: its ComponentBatchLike protocol calls this (common/viz/arrow.py)
_.as_arrow_array

# sguide/bench/mutate.py: the mutations are called by their names (MUTATIONS, getattr)
_.bit_flip
_.random_bytes
_.schema_version
_.huge_size
_.wrong_shape
_.missing_field
_.wrong_kind
_.bad_field

# stable-baselines3: the method sguide/bench/time_to_success.py replaces on SB3's model
_._update_learning_rate

# rosbags message fields that tests/test_ros2_interop.py sets for rclpy to read
_.angle_max
_.scan_time

# common/config/method.py: TrainConfig.log_every is never read, but old config files and
# checkpoints set it (an unknown key is an error): to go with the next format change
_.log_every

# tests/test_docs.py: a toy config section's field, read through dataclasses.fields
_.speed
