"""The RoboFlow4D world model: encoders, 3D perceiver, FlowDiT and v-prediction diffusion."""
