"""One agent per robot: camera -> TaskNet query -> local R2SNet refinement -> NMS ->
detections published; presence announced; adapters pulled and hot-swapped.

Imports `perception_common` and the TaskNet client (`cloud_tasknet.client`); never `fleet`."""
