"""Reading and writing files: meshes, camera files and projects, COCO, detections, archives; user input refused by name."""
