//! Scene loaders, cameras, few-shot splits and initial points.
