"""From raw footage to rectified HDR images, in the order the data flows: footage (the folder's
contract, raw decoding), detect (LED targets), geometry (camera model), holder (markers),
hdr (exposure merging), calibrate (geometric and radiometric calibration), rectify
(registration across steps, rectified images).

Works on real footage alone: it imports neither tvbtf.simulation nor tvbtf.quality."""
