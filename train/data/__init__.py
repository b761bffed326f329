"""Every data set and where it comes from: the music-to-dance records and their loaders
(synthetic set, ballroom mocap, AIST++, OpenPose folders), fixed-length training windows, real
human motion (mocap, CMU BVH, AIST++ pickles) in the 21-joint skeleton, the synthetic world, and
a dancer folder made from a video. Stands on nothing else of ``train``."""
