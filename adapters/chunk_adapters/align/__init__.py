"""The hosts' own alignment numerics: VGGT-Long's confidence-weighted IRLS (irls), SwiftVGGT's overlap mask and Umeyama (swift)."""
