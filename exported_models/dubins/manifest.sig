{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "3cefaf62a464815c7d3b551bcea4e498b4ea9c4e2ecba33337ed56e55bf50ad8",
  "key_id": "ff91e6ed2f0be265",
  "signature": "uqGijr7KGoFBvXG7/iVzEaTTg1PmYDjnXxmavB68M7Ch6HOnnujd8PXVwBYsI9sXSP8ZC3wZhhQg9Uo4Yh9ZBg=="
}
