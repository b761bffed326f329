"""The real-music training corpus (``dance2video-train corpus``): recorded songs
(``real_music.json``), danced by a teacher, the motion graph of real dancers' clips retimed
onto each song's beats, into a data set the generator trains on."""
