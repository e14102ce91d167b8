# Crosstalk calibration: a clip with each LED alone (on the white card), then all on.
name: crosstalk calibration
steps:
  - prompt: {message: "Place the white calibration card at the drop position"}
  - crosstalk: {frames: 5}
