# The planning decoder of a camera student (every tensor outside its perception modules: what
# OPTED fine-tunes), sent by the trainer after each update to every worker group's student, which
# loads it between two steps. Self-contained, so a student on another machine needs no shared
# file system: the student checks sha256, the architecture and every tensor's name and shape, and
# refuses (keeping the decoder it drives with) on any mismatch.

std_msgs/Header header    # stamp: the trainer's time of publication
uint32 version            # the trainer's update count (iteration) these weights come from
string student_config     # the student's StudentConfig as JSON (opted_student.models.architecture_json)
string sha256             # hex SHA-256 of data
uint8[] data              # torch.save of the decoder's state dict (tensors only: loads with weights_only)
