"""The labelling loop: which recorded frames are worth a person's time (``selection``, on
``embeddings``), the labelling task with pre-labels for CVAT and Label Studio and the corrected
file read back (``export``, ``label_studio``, ``cvat``, ``importing``), and the simulator's
ground truth playing the person (``sim_labeller``)."""
