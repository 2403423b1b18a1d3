"""The cloud TaskNet: a general door detector that answers Zenoh queries with its k most
confident raw proposals ``[cx, cy, w, h, conf, p_closed, p_open]`` (NMS and thresholds off).

Imports only `perception_common`; never `fleet` or `robot_agent`."""
