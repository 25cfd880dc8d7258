"""Neural networks of Disp R-CNN: iDispNet (the instance disparity network, a PSMNet)."""
