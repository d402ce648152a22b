//! Dense grasp labels per object and scene collision of label grasps. (to be written)
