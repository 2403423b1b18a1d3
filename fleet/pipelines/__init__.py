"""Training pipelines that render the simulated world and train models: the TaskNet
(``tasknet_train``) and R2SNet's leave-one-out pre-training (``r2snet_pretrain``)."""
