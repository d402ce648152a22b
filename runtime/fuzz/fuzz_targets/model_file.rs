#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| econgrasp_runtime::fuzz::model_file(data));
