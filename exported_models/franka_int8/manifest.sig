{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "ff23f9af9698a1bcac5eed81c683ed7abd9985656af324d7fc2616292c73c7b9",
  "key_id": "2a765bda3671f2a9",
  "signature": "5LfS5Pm7n2LTOOdGclGb6ablEUcGBWhBNR15dqlPtieyQIKOFHmgcOZq3891kRaAjqfvwVqBcunsbjso8qQMDw=="
}
